"""CrowdNav's action space and the one-step look-ahead over it, batched over worlds.

Action space (CrowdNav's holonomic ``build_action_space``): the stop action (0, 0) first,
then 5 speeds ``(exp((i + 1) / 5) - 1) / (e - 1) * v_pref`` (i = 0..4) times 16 headings
``2 pi j / 16``: 81 velocities in m/s, speed outer, heading inner.

Look-ahead (CrowdNav's ``query_env`` mode: the policy asks the simulator what one step
would bring). The robot is invisible to the humans, so their next state does not depend on
the robot's action: it is computed ONCE per step for all B worlds by the env's own
kernel (a scratch :class:`envsim.world.World` loaded from the privileged
:class:`~envsim.state.FullState` and stepped once), and then for each of the K actions
only the robot's part is evaluated, in one numba kernel over (B, K): the closest surface
distance over the step, the outcome and reward by the preset's rules (fapl: the paper's
Eq. 1), the robot's next heading and which humans its field of view would hold, and the
observation it would get, laid out exactly as the env's.

Exactness: the rewards, outcomes and observations equal those of stepping a copy of the
env with each action (tested against that brute force), with one documented gap: the
scratch world gives humans who reach their goal during the step no new goal (the env
draws one from its private pool), which only changes the heading of such a human if it
is standing still (speed <= ``still_speed``), where the heading falls back to the goal
direction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from envsim.events import OUTCOME_NONE, outcome_and_reward
from envsim.geometry import heading_of, in_fov, point_to_segment_dist
from envsim.scenarios import CrowdNavConfig, FaplConfig
from envsim.state import FullState
from envsim.world import (
    HGX,
    HGY,
    HHEAD,
    HPX,
    HPY,
    HRAD,
    HVPREF,
    HVX,
    HVY,
    I_REGOAL,
    RGX,
    RGY,
    RPX,
    RPY,
    RRAD,
    RSTEPS,
    RTIME,
    RVMAX,
    RVMIN,
    RVX,
    RVY,
    World,
)

__all__ = ["SPEEDS", "HEADINGS", "action_space", "Lookahead", "LookaheadResult", "Prediction"]

SPEEDS = 5
HEADINGS = 16
_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


def action_space(v_pref: np.ndarray | float) -> np.ndarray:
    """CrowdNav's 81 holonomic actions for robots of max speed ``v_pref``: (..., 81, 2) m/s."""
    v = np.asarray(v_pref, dtype=np.float64)
    speeds = np.array([(math.exp((i + 1) / SPEEDS) - 1) / (math.e - 1) for i in range(SPEEDS)])
    angles = np.linspace(0, 2 * np.pi, HEADINGS, endpoint=False)
    unit = np.zeros((1 + SPEEDS * HEADINGS, 2))
    unit[1:, 0] = (speeds[:, None] * np.cos(angles)[None, :]).ravel()
    unit[1:, 1] = (speeds[:, None] * np.sin(angles)[None, :]).ravel()
    return v[..., None, None] * unit


@dataclass(frozen=True)
class LookaheadResult:
    """What each action would bring, per world b and action k.

    ``actions`` (B, K, 2) m/s; ``reward`` (B, K); ``outcome`` (B, K) int8 (the
    ``envsim.events.OUTCOME_*`` codes; ``OUTCOME_NAMES`` names them); ``obs_robot``
    (B, K, 10) float32, ``obs_humans`` (B, K, N, 4) float32, ``mask`` (B, K, N) int8: the
    env's observation after the step.
    """

    actions: np.ndarray
    reward: np.ndarray
    outcome: np.ndarray
    obs_robot: np.ndarray
    obs_humans: np.ndarray
    mask: np.ndarray

    @property
    def done(self) -> np.ndarray:
        return self.outcome != OUTCOME_NONE


@numba.njit(**_JIT)
def _robot_step(
    actions,  # (B, K, 2)
    r_pos,  # (B, 2)
    r_goal,  # (B, 2)
    r_rad,  # (B,)
    r_vmax,  # (B,)
    r_vmin,  # (B,)
    t,  # (B,)
    h_pos,  # (B, N, 2) before the step
    h_vel,  # (B, N, 2) before the step
    h_rad,  # (B, N)
    h_new_pos,  # (B, N, 2) after the step (action-independent)
    h_new_vel,  # (B, N, 2)
    h_new_head,  # (B, N)
    present,  # (B, N) bool: humans the look-ahead knows of
    prm,  # dt, time_limit, danger, success, collision, factor, cos_half_fov, still
    crowdnav,
    clip,
    full_fov,
    reward,
    outcome,
    obs_r,
    obs_h,
    mask,
):
    nb, nk = actions.shape[0], actions.shape[1]
    n = h_pos.shape[1]
    dt = prm[0]
    danger_d = prm[2]
    for b in range(nb):
        rpx = r_pos[b, 0]
        rpy = r_pos[b, 1]
        rr = r_rad[b]
        vmax = r_vmax[b]
        for k in range(nk):
            ax = actions[b, k, 0]
            ay = actions[b, k, 1]
            speed = math.sqrt(ax * ax + ay * ay)
            if clip and speed > vmax:
                ax = ax * (vmax / speed)
                ay = ay * (vmax / speed)
            dmin = np.inf
            for i in range(n):
                if not present[b, i]:
                    continue
                px = h_pos[b, i, 0] - rpx
                py = h_pos[b, i, 1] - rpy
                if crowdnav:
                    hvx = h_vel[b, i, 0]
                    hvy = h_vel[b, i, 1]
                else:
                    hvx = h_new_vel[b, i, 0]
                    hvy = h_new_vel[b, i, 1]
                vx = hvx - ax
                vy = hvy - ay
                ex = px + vx * dt
                ey = py + vy * dt
                d = point_to_segment_dist(px, py, ex, ey, 0.0, 0.0) - h_rad[b, i] - rr
                if d < dmin:
                    dmin = d
            collision = dmin < 0
            gdx = (rpx + ax * dt) - r_goal[b, 0]
            gdy = (rpy + ay * dt) - r_goal[b, 1]
            reaching_goal = math.sqrt(gdx * gdx + gdy * gdy) < rr
            r, oc = outcome_and_reward(
                crowdnav,
                collision,
                reaching_goal,
                dmin,
                t[b],
                dt,
                prm[1],
                danger_d,
                prm[3],
                prm[4],
                prm[5],
            )
            reward[b, k] = r
            outcome[b, k] = oc
            nx = rpx + ax * dt
            ny = rpy + ay * dt
            hd = heading_of(ax, ay, r_goal[b, 0] - nx, r_goal[b, 1] - ny, prm[7])
            ch = math.cos(hd)
            sh = math.sin(hd)
            obs_r[b, k, 0] = ax
            obs_r[b, k, 1] = ay
            obs_r[b, k, 2] = vmax
            obs_r[b, k, 3] = r_vmin[b]
            obs_r[b, k, 4] = nx
            obs_r[b, k, 5] = ny
            obs_r[b, k, 6] = rr
            obs_r[b, k, 7] = hd
            obs_r[b, k, 8] = r_goal[b, 0]
            obs_r[b, k, 9] = r_goal[b, 1]
            for i in range(n):
                hx = h_new_pos[b, i, 0]
                hy = h_new_pos[b, i, 1]
                vis = present[b, i] and (full_fov or in_fov(hx - nx, hy - ny, ch, sh, prm[6]))
                mask[b, k, i] = 1 if vis else 0
                if vis:
                    obs_h[b, k, i, 0] = hx
                    obs_h[b, k, i, 1] = hy
                    obs_h[b, k, i, 2] = math.cos(h_new_head[b, i])
                    obs_h[b, k, i, 3] = math.sin(h_new_head[b, i])


@dataclass(frozen=True)
class Prediction:
    """The robot's own knowledge of the humans (non-privileged look-ahead): ``position``,
    ``velocity`` (B, N, 2) now, ``heading``, ``radius`` (B, N), ``present`` (B, N) bool.
    Each known human is propagated at constant velocity for one step; unknown ones are
    ignored by the reward and stay unobserved."""

    position: np.ndarray
    velocity: np.ndarray
    heading: np.ndarray
    radius: np.ndarray
    present: np.ndarray


class Lookahead:
    """One-step look-ahead for worlds of scenario config ``cfg`` (see the module docstring)."""

    def __init__(self, cfg: FaplConfig | CrowdNavConfig) -> None:
        self.cfg = cfg
        self.crowdnav = isinstance(cfg, CrowdNavConfig)
        self._scratch: World | None = None
        self._prm = np.array(
            [
                cfg.time_step,
                cfg.effective_time_limit,
                cfg.discomfort_dist,
                cfg.success_reward,
                cfg.collision_penalty,
                cfg.discomfort_penalty_factor,
                math.cos(cfg.fov / 2),
                cfg.still_speed,
            ]
        )
        self._full_fov = cfg.fov >= 2 * math.pi - 1e-12

    def humans_next(self, state: FullState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The humans' next positions, velocities (B, N, 2) and headings (B, N), computed
        once for all worlds by the env's kernel (they do not depend on the robot)."""
        b = state.robot.position.shape[0]
        if self._scratch is None or self._scratch.num_worlds != b:
            self._scratch = World(self.cfg, b)
            self._scratch.iprm[I_REGOAL] = 0  # the pool is private to the env
        w = self._scratch
        h = state.humans
        w.H[..., HPX], w.H[..., HPY] = h.position[..., 0], h.position[..., 1]
        w.H[..., HVX], w.H[..., HVY] = h.velocity[..., 0], h.velocity[..., 1]
        w.H[..., HGX], w.H[..., HGY] = h.goal[..., 0], h.goal[..., 1]
        w.H[..., HRAD] = h.radius
        w.H[..., HVPREF] = h.v_pref
        r = state.robot
        w.R[:, RPX], w.R[:, RPY] = r.position[:, 0], r.position[:, 1]
        w.R[:, RVX], w.R[:, RVY] = r.velocity[:, 0], r.velocity[:, 1]
        w.R[:, RGX], w.R[:, RGY] = r.goal[:, 0], r.goal[:, 1]
        w.R[:, RRAD] = r.radius
        w.R[:, RVMAX] = r.v_pref
        w.R[:, RVMIN] = r.v_min
        w.R[:, RTIME] = state.time
        w.R[:, RSTEPS] = state.steps
        w.step(np.ones(b, dtype=np.bool_), np.zeros((b, 2)))
        return (
            w.H[..., HPX : HPY + 1].copy(),
            w.H[..., HVX : HVY + 1].copy(),
            w.H[..., HHEAD].copy(),
        )

    def __call__(
        self,
        state: FullState,
        actions: np.ndarray | None = None,
        humans: Prediction | None = None,
    ) -> LookaheadResult:
        """Evaluate ``actions`` (B, K, 2) m/s (default: the 81 actions) from batched ``state``.

        ``humans``: None (query the simulator, every human with its true state: CrowdNav's
        ``query_env``), or the robot's own :class:`Prediction` of the humans it knows of
        (CrowdNav's ``propagate``); the robot's part always comes from ``state``.
        """
        if not state.batched:
            raise ValueError("Lookahead needs a batched FullState")
        r = state.robot
        if actions is None:
            actions = action_space(r.v_pref)
        n = len(state.humans)
        h = state.humans
        if humans is None:
            new_pos, new_vel, new_head = self.humans_next(state)
            now_pos, now_vel, radius = h.position, h.velocity, h.radius
            present = np.ones((r.position.shape[0], n), dtype=np.bool_)
        else:
            now_pos, now_vel, radius = humans.position, humans.velocity, humans.radius
            new_pos = now_pos + now_vel * self.cfg.time_step
            new_vel, new_head, present = now_vel, humans.heading, humans.present
        return self._evaluate(
            actions,
            (r.position, r.goal, r.radius, r.v_pref, r.v_min, state.time),
            (now_pos, now_vel, radius, new_pos, new_vel, new_head, present),
        )

    def predicted(
        self,
        actions: np.ndarray,
        robot: tuple[np.ndarray, ...],
        humans: Prediction,
    ) -> LookaheadResult:
        """The look-ahead on the robot's own :class:`Prediction` alone, from any robot
        state: ``robot`` = (position (B, 2), goal (B, 2), radius, v_pref, v_min, time (B,))
        (what the planner of :mod:`trainer.baselines.planning` needs at its tree's inner
        nodes, which no :class:`FullState` describes)."""
        now_pos, now_vel = humans.position, humans.velocity
        new_pos = now_pos + now_vel * self.cfg.time_step
        return self._evaluate(
            actions,
            robot,
            (now_pos, now_vel, humans.radius, new_pos, now_vel, humans.heading, humans.present),
        )

    def _evaluate(self, actions, robot, humans) -> LookaheadResult:
        actions = np.ascontiguousarray(actions, dtype=np.float64)
        nb, nk = actions.shape[:2]
        r_pos, r_goal, r_rad, r_vmax, r_vmin, t = robot
        now_pos, now_vel, radius, new_pos, new_vel, new_head, present = humans
        n = np.shape(present)[1]
        reward = np.zeros((nb, nk))
        outcome = np.zeros((nb, nk), dtype=np.int8)
        obs_r = np.zeros((nb, nk, 10), dtype=np.float32)
        obs_h = np.zeros((nb, nk, n, 4), dtype=np.float32)
        mask = np.zeros((nb, nk, n), dtype=np.int8)
        f64 = np.float64
        _robot_step(
            actions,
            np.ascontiguousarray(r_pos, dtype=f64),
            np.ascontiguousarray(r_goal, dtype=f64),
            np.ascontiguousarray(r_rad, dtype=f64),
            np.ascontiguousarray(r_vmax, dtype=f64),
            np.ascontiguousarray(r_vmin, dtype=f64),
            np.ascontiguousarray(np.broadcast_to(np.asarray(t, dtype=f64), (nb,))),
            np.ascontiguousarray(now_pos, dtype=f64),
            np.ascontiguousarray(now_vel, dtype=f64),
            np.ascontiguousarray(radius, dtype=f64),
            np.ascontiguousarray(new_pos, dtype=f64),
            np.ascontiguousarray(new_vel, dtype=f64),
            np.ascontiguousarray(new_head, dtype=f64),
            np.ascontiguousarray(present, dtype=np.bool_),
            self._prm,
            self.crowdnav,
            bool(self.cfg.clip_action),
            self._full_fov,
            reward,
            outcome,
            obs_r,
            obs_h,
            mask,
        )
        return LookaheadResult(actions, reward, outcome, obs_r, obs_h, mask)
