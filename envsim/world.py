"""B crowd worlds as packed arrays, stepped together by one numba kernel.

This is the simulation core behind :class:`envsim.env.CrowdEnv` (B = 1) and
:class:`envsim.vector.CrowdVectorEnv`; both run the same kernel, so a world's trajectory
does not depend on how many worlds are stepped with it (bit for bit).

State layout (float64; a world is one row):

``H`` (B, N, 10) humans: ``px py vx vy gx gy radius v_pref heading visible``
``R`` (B, 12) robot: ``px py vx vy gx gy radius v_max v_min time steps heading``

Packing keeps the per-step cost low: one kernel call takes a dozen arguments, and a
snapshot of the state at the start of a step (for :attr:`CrowdEnv.step_record`) is two
array copies.

Float path (CrowdNav's): positions and times are float64; ORCA gets float32 copies of
positions, velocities, ``float32(radius + orca_radius_margin)``, ``float32(v_pref)`` and the
preferred velocity computed in float64 and rounded to float32; its float32 result is the
new velocity (held exactly in float64); ``p += v * dt`` in float64.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from envsim.events import (
    F_COLLISION,
    F_DANGER,
    F_DISCOMFORT,
    F_GOAL,
    F_TIMEOUT,
    FLAG_NAMES,
    OUTCOME_COLLISION,
    OUTCOME_NONE,
    OUTCOME_SUCCESS,
    OUTCOME_TIMEOUT,
    outcome_and_reward,
)
from envsim.geometry import heading_of, in_fov, point_to_segment_dist
from envsim.orca import orca_step_batch
from envsim.scenarios import CrowdNavConfig, FaplConfig, StartState, goal_pool_size
from envsim.state import FullState, HumansFullState, RobotFullState

__all__ = ["World", "full_state"]

# Column indices (see module docstring).
HPX, HPY, HVX, HVY, HGX, HGY, HRAD, HVPREF, HHEAD, HVIS = range(10)
RPX, RPY, RVX, RVY, RGX, RGY, RRAD, RVMAX, RVMIN, RTIME, RSTEPS, RHEAD = range(12)
H_COLS, R_COLS = 10, 12


# prm (float64) and iprm (int64) slots.
(
    P_DT,
    P_TIME_LIMIT,
    P_DANGER,
    P_DISCOMFORT,
    P_SUCCESS,
    P_COLLISION,
    P_FACTOR,
    P_ORCA_MARGIN,
    P_NEIGHBOR_DIST,
    P_HORIZON,
    P_COS_HALF_FOV,
    P_STILL,
    P_GOAL_MIN,
) = range(13)
N_PRM = 13
I_RULES, I_MAX_NEIGHBORS, I_FULL_FOV, I_REGOAL, I_CLIP = range(5)
RULES_FAPL, RULES_CROWDNAV = 0, 1

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@numba.njit(**_JIT)
def _observe_world(b, H, R, prm, iprm, obs_r, obs_h, mask):
    """Headings, field-of-view flags and the observation of world ``b`` (in place)."""
    still = prm[P_STILL]
    px = R[b, RPX]
    py = R[b, RPY]
    hd = heading_of(R[b, RVX], R[b, RVY], R[b, RGX] - px, R[b, RGY] - py, still)
    R[b, RHEAD] = hd
    ch = math.cos(hd)
    sh = math.sin(hd)
    cos_half = prm[P_COS_HALF_FOV]
    full = iprm[I_FULL_FOV] != 0
    obs_r[b, 0] = R[b, RVX]
    obs_r[b, 1] = R[b, RVY]
    obs_r[b, 2] = R[b, RVMAX]
    obs_r[b, 3] = R[b, RVMIN]
    obs_r[b, 4] = px
    obs_r[b, 5] = py
    obs_r[b, 6] = R[b, RRAD]
    obs_r[b, 7] = hd
    obs_r[b, 8] = R[b, RGX]
    obs_r[b, 9] = R[b, RGY]
    for i in range(H.shape[1]):
        hx = H[b, i, HPX]
        hy = H[b, i, HPY]
        beta = heading_of(H[b, i, HVX], H[b, i, HVY], H[b, i, HGX] - hx, H[b, i, HGY] - hy, still)
        H[b, i, HHEAD] = beta
        vis = full or in_fov(hx - px, hy - py, ch, sh, cos_half)
        H[b, i, HVIS] = 1.0 if vis else 0.0
        mask[b, i] = 1 if vis else 0
        if vis:
            obs_h[b, i, 0] = hx
            obs_h[b, i, 1] = hy
            obs_h[b, i, 2] = math.cos(beta)
            obs_h[b, i, 3] = math.sin(beta)
        else:
            obs_h[b, i, 0] = 0.0
            obs_h[b, i, 1] = 0.0
            obs_h[b, i, 2] = 0.0
            obs_h[b, i, 3] = 0.0


@numba.njit(**_JIT)
def _load_world(
    b,
    rp,
    rg,
    hp,
    hg,
    hr,
    hs,
    pool_new,
    robot_radius,
    v_max,
    v_min,
    H,
    R,
    pool,
    pool_i,
    prm,
    iprm,
    act,
    reward,
    flags,
    min_dist,
    outcome,
    obs_r,
    obs_h,
    mask,
):
    """Write a start state into world ``b`` (at rest, time 0), clear its step outputs,
    observe it and store its static robot-human surface distance."""
    for j in range(R.shape[1]):
        R[b, j] = 0.0
    R[b, RPX] = rp[0]
    R[b, RPY] = rp[1]
    R[b, RGX] = rg[0]
    R[b, RGY] = rg[1]
    R[b, RRAD] = robot_radius
    R[b, RVMAX] = v_max
    R[b, RVMIN] = v_min
    d = np.inf
    for i in range(H.shape[1]):
        for j in range(H.shape[2]):
            H[b, i, j] = 0.0
        H[b, i, HPX] = hp[i, 0]
        H[b, i, HPY] = hp[i, 1]
        H[b, i, HGX] = hg[i, 0]
        H[b, i, HGY] = hg[i, 1]
        H[b, i, HRAD] = hr[i]
        H[b, i, HVPREF] = hs[i]
        dx = hp[i, 0] - rp[0]
        dy = hp[i, 1] - rp[1]
        di = math.sqrt(dx * dx + dy * dy) - hr[i] - robot_radius
        if di < d:
            d = di
    for k in range(pool.shape[1]):
        pool[b, k, 0] = pool_new[k, 0]
        pool[b, k, 1] = pool_new[k, 1]
    pool_i[b] = 0
    act[b, 0] = 0.0
    act[b, 1] = 0.0
    reward[b] = 0.0
    for j in range(flags.shape[1]):
        flags[b, j] = False
    outcome[b] = OUTCOME_NONE
    min_dist[b] = d
    _observe_world(b, H, R, prm, iprm, obs_r, obs_h, mask)


@numba.njit(**_JIT)
def _step(
    sel,
    action,
    H,
    R,
    pool,
    pool_i,
    prm,
    iprm,
    act_out,
    reward,
    flags,
    min_dist,
    outcome,
    obs_r,
    obs_h,
    mask,
):
    """Step the worlds ``b`` with ``sel[b]``; see :meth:`World.step` for the rules."""
    nb = H.shape[0]
    n = H.shape[1]
    dt = prm[P_DT]
    crowdnav = iprm[I_RULES] == RULES_CROWDNAV
    margin = prm[P_ORCA_MARGIN]

    # --- 1. ORCA for all humans of all selected worlds (the robot is invisible). ---
    pos32 = np.empty((nb, n, 2), dtype=np.float32)
    vel32 = np.empty((nb, n, 2), dtype=np.float32)
    pref32 = np.empty((nb, n, 2), dtype=np.float32)
    rad32 = np.empty((nb, n), dtype=np.float32)
    spd32 = np.empty((nb, n), dtype=np.float32)
    active = np.zeros((nb, n), dtype=np.bool_)
    new32 = np.zeros((nb, n, 2), dtype=np.float32)
    for b in range(nb):
        if not sel[b]:
            continue
        for i in range(n):
            px = H[b, i, HPX]
            py = H[b, i, HPY]
            dx = H[b, i, HGX] - px
            dy = H[b, i, HGY] - py
            dist = math.sqrt(dx * dx + dy * dy)
            if crowdnav:
                # CrowdNav: velocity / speed if speed > 1 else velocity (unit preferred speed).
                if dist > 1:
                    dx = dx / dist
                    dy = dy / dist
            else:
                vp = H[b, i, HVPREF]
                if dist > vp:
                    dx = dx / dist * vp
                    dy = dy / dist * vp
            pos32[b, i, 0] = px
            pos32[b, i, 1] = py
            vel32[b, i, 0] = H[b, i, HVX]
            vel32[b, i, 1] = H[b, i, HVY]
            pref32[b, i, 0] = dx
            pref32[b, i, 1] = dy
            rad32[b, i] = H[b, i, HRAD] + margin
            spd32[b, i] = H[b, i, HVPREF]
            active[b, i] = True
    orca_step_batch(
        pos32,
        vel32,
        pref32,
        rad32,
        spd32,
        active,
        dt,
        prm[P_NEIGHBOR_DIST],
        iprm[I_MAX_NEIGHBORS],
        prm[P_HORIZON],
        new32,
    )

    # --- 2. Robot action, events, reward, motion, regoal, observation per world. ---
    clip = iprm[I_CLIP] != 0
    danger_d = prm[P_DANGER]
    for b in range(nb):
        if not sel[b]:
            continue
        ax = action[b, 0]
        ay = action[b, 1]
        vmax = R[b, RVMAX]
        speed = math.sqrt(ax * ax + ay * ay)
        if clip and speed > vmax:
            ax = ax * (vmax / speed)
            ay = ay * (vmax / speed)
        act_out[b, 0] = ax
        act_out[b, 1] = ay

        rpx = R[b, RPX]
        rpy = R[b, RPY]
        rr = R[b, RRAD]
        # Closest surface distance over the step along the relative motion (CrowdNav's
        # segment rule). CrowdNav uses the human's velocity *before* this step's ORCA
        # update; fapl the velocity it actually moves with.
        dmin = np.inf
        for i in range(n):
            px = H[b, i, HPX] - rpx
            py = H[b, i, HPY] - rpy
            if crowdnav:
                hvx = H[b, i, HVX]
                hvy = H[b, i, HVY]
            else:
                hvx = np.float64(new32[b, i, 0])
                hvy = np.float64(new32[b, i, 1])
            vx = hvx - ax
            vy = hvy - ay
            ex = px + vx * dt
            ey = py + vy * dt
            d = point_to_segment_dist(px, py, ex, ey, 0.0, 0.0) - H[b, i, HRAD] - rr
            if d < dmin:
                dmin = d
        collision = dmin < 0
        gdx = (rpx + ax * dt) - R[b, RGX]
        gdy = (rpy + ay * dt) - R[b, RGY]
        reaching_goal = math.sqrt(gdx * gdx + gdy * gdy) < rr
        t = R[b, RTIME]

        r, oc = outcome_and_reward(
            crowdnav,
            collision,
            reaching_goal,
            dmin,
            t,
            dt,
            prm[P_TIME_LIMIT],
            danger_d,
            prm[P_SUCCESS],
            prm[P_COLLISION],
            prm[P_FACTOR],
        )
        reward[b] = r
        outcome[b] = oc
        min_dist[b] = dmin
        flags[b, F_COLLISION] = oc == OUTCOME_COLLISION
        flags[b, F_GOAL] = oc == OUTCOME_SUCCESS
        flags[b, F_TIMEOUT] = oc == OUTCOME_TIMEOUT
        flags[b, F_DISCOMFORT] = dmin < prm[P_DISCOMFORT]
        flags[b, F_DANGER] = dmin < danger_d

        # Move everyone.
        R[b, RPX] = rpx + ax * dt
        R[b, RPY] = rpy + ay * dt
        R[b, RVX] = ax
        R[b, RVY] = ay
        R[b, RTIME] = t + dt
        R[b, RSTEPS] += 1.0
        for i in range(n):
            vx = np.float64(new32[b, i, 0])
            vy = np.float64(new32[b, i, 1])
            H[b, i, HPX] = H[b, i, HPX] + vx * dt
            H[b, i, HPY] = H[b, i, HPY] + vy * dt
            H[b, i, HVX] = vx
            H[b, i, HVY] = vy

        # New goals for humans that reached theirs (fapl): the next pool entry far enough
        # away; if the pool runs dry the human keeps its goal until the pool is refilled.
        if iprm[I_REGOAL] != 0:
            p_len = pool.shape[1]
            gmin = prm[P_GOAL_MIN]
            for i in range(n):
                hx = H[b, i, HPX]
                hy = H[b, i, HPY]
                dx = hx - H[b, i, HGX]
                dy = hy - H[b, i, HGY]
                if math.sqrt(dx * dx + dy * dy) < H[b, i, HRAD]:
                    while pool_i[b] < p_len:
                        cx = pool[b, pool_i[b], 0]
                        cy = pool[b, pool_i[b], 1]
                        pool_i[b] += 1
                        ddx = cx - hx
                        ddy = cy - hy
                        if math.sqrt(ddx * ddx + ddy * ddy) >= gmin:
                            H[b, i, HGX] = cx
                            H[b, i, HGY] = cy
                            break

        _observe_world(b, H, R, prm, iprm, obs_r, obs_h, mask)


class World:
    """``num_worlds`` worlds of one scenario config, with their observation buffers.

    Attributes (views of world ``b`` are ``attr[b]``):
        H, R: the packed state (module docstring).
        pool (B, P, 2), pool_i (B,): regoal candidates and the next one's index.
        obs_robot (B, 10) float32, obs_humans (B, N, 4) float32, mask (B, N) int8: the
            observation of the current state.
        action (B, 2): the (clipped) action of the last step; reward (B,), flags (B, 5)
            bool (columns ``envsim.events.F_*``), min_distance (B,), outcome (B,) int8
            (``envsim.events.OUTCOME_*``): what the last step produced.
    """

    def __init__(self, cfg: FaplConfig | CrowdNavConfig, num_worlds: int):
        if not isinstance(cfg, FaplConfig | CrowdNavConfig):
            raise ValueError(
                f"cfg must be a FaplConfig or CrowdNavConfig, got {type(cfg).__name__}"
            )
        if isinstance(num_worlds, bool) or not isinstance(num_worlds, int | np.integer):
            raise ValueError(f"num_worlds must be a positive integer, got {num_worlds!r}")
        if num_worlds < 1:
            raise ValueError(f"num_worlds must be >= 1, got {num_worlds}")
        self.cfg = cfg
        b = int(num_worlds)
        n = cfg.humans
        self.num_worlds = b
        self.humans = n
        self.crowdnav = isinstance(cfg, CrowdNavConfig)
        self.H = np.zeros((b, n, H_COLS))
        self.R = np.zeros((b, R_COLS))
        regoal = not self.crowdnav and n > 0
        p = goal_pool_size(n) if regoal else 0
        self.pool = np.zeros((b, p, 2))
        self.pool_i = np.zeros(b, dtype=np.int64)
        self.obs_robot = np.zeros((b, 10), dtype=np.float32)
        self.obs_humans = np.zeros((b, n, 4), dtype=np.float32)
        self.mask = np.zeros((b, n), dtype=np.int8)
        self.action = np.zeros((b, 2))
        self.reward = np.zeros(b)
        self.flags = np.zeros((b, len(FLAG_NAMES)), dtype=np.bool_)
        self.min_distance = np.full(b, np.inf)
        self.outcome = np.zeros(b, dtype=np.int8)

        prm = np.zeros(N_PRM)
        prm[P_DT] = cfg.time_step
        prm[P_TIME_LIMIT] = cfg.effective_time_limit
        prm[P_DANGER] = cfg.discomfort_dist
        prm[P_DISCOMFORT] = cfg.discomfort_margin
        prm[P_SUCCESS] = cfg.success_reward
        prm[P_COLLISION] = cfg.collision_penalty
        prm[P_FACTOR] = cfg.discomfort_penalty_factor
        prm[P_ORCA_MARGIN] = cfg.orca_radius_margin
        prm[P_NEIGHBOR_DIST] = cfg.orca_neighbor_dist
        prm[P_HORIZON] = cfg.orca_time_horizon
        prm[P_COS_HALF_FOV] = math.cos(cfg.fov / 2)
        prm[P_STILL] = cfg.still_speed
        prm[P_GOAL_MIN] = getattr(cfg, "goal_min_dist", 0.0)
        iprm = np.zeros(5, dtype=np.int64)
        iprm[I_RULES] = RULES_CROWDNAV if self.crowdnav else RULES_FAPL
        iprm[I_MAX_NEIGHBORS] = min(int(cfg.orca_max_neighbors), max(n - 1, 0))
        iprm[I_FULL_FOV] = 1 if cfg.fov >= 2 * math.pi - 1e-12 else 0
        iprm[I_REGOAL] = 1 if regoal else 0
        iprm[I_CLIP] = 1 if cfg.clip_action else 0
        self.prm = prm
        self.iprm = iprm

    # ------------------------------------------------------------------ state
    def _arrays(self) -> tuple[np.ndarray, ...]:
        """The state and parameter arrays every kernel takes, in the kernels' order."""
        return (
            self.H,
            self.R,
            self.pool,
            self.pool_i,
            self.prm,
            self.iprm,
            self.action,
            self.reward,
            self.flags,
            self.min_distance,
            self.outcome,
            self.obs_robot,
            self.obs_humans,
            self.mask,
        )

    def load(self, b: int, start: StartState) -> None:
        """Put world ``b`` at ``start`` (time 0, everyone at rest); observe it."""
        cfg = self.cfg
        _load_world(
            b,
            start.robot_position,
            start.robot_goal,
            start.human_position,
            start.human_goal,
            start.human_radius,
            start.human_v_pref,
            start.goal_pool if self.pool.shape[1] else self.pool[b],
            cfg.robot_radius,
            cfg.robot_v_max,
            cfg.robot_v_min,
            *self._arrays(),
        )

    def pool_low(self) -> np.ndarray:
        """Indices of worlds whose regoal pool has fewer than N entries left."""
        if not self.pool.shape[1]:
            return np.zeros(0, dtype=np.int64)
        return np.flatnonzero(self.pool_i > self.pool.shape[1] - self.humans)

    def refill_pool(self, b: int, rng: np.random.Generator) -> None:
        """A fresh regoal pool for world ``b`` drawn from ``rng`` (same area as the starts)."""
        x0, x1, y0, y1 = self.cfg.sample_bounds
        u = rng.random((self.pool.shape[1], 2))
        self.pool[b, :, 0] = x0 + (x1 - x0) * u[:, 0]
        self.pool[b, :, 1] = y0 + (y1 - y0) * u[:, 1]
        self.pool_i[b] = 0

    def step(self, sel: np.ndarray, action: np.ndarray) -> None:
        """Advance the worlds with ``sel`` (bool (B,)) by one step with ``action`` (B, 2) m/s.

        Order (CrowdNav's): (1) every human's ORCA velocity from the current state;
        (2) the action, its norm clipped to v_max if ``cfg.clip_action``; the closest robot-human surface distance
        over the step; goal reached if ``|p + a dt - g| < radius``; (3) outcome and reward
        by the preset's rules; (4) everyone moves, time advances; (5) fapl: humans at their
        goal take new ones; (6) the new observation.
        """
        _step(
            sel,
            action,
            *self._arrays(),
        )


def full_state(world: World, index: int | None = None) -> FullState:
    """Copies of the state of world ``index`` (unbatched) or of all worlds (batched)."""
    sl = slice(None) if index is None else index
    H = world.H[sl]
    R = world.R[sl]
    robot = RobotFullState(
        position=R[..., RPX : RPY + 1].copy(),
        velocity=R[..., RVX : RVY + 1].copy(),
        radius=R[..., RRAD].copy(),
        v_pref=R[..., RVMAX].copy(),
        v_min=R[..., RVMIN].copy(),
        goal=R[..., RGX : RGY + 1].copy(),
        heading=R[..., RHEAD].copy(),
    )
    humans = HumansFullState(
        position=H[..., HPX : HPY + 1].copy(),
        velocity=H[..., HVX : HVY + 1].copy(),
        radius=H[..., HRAD].copy(),
        goal=H[..., HGX : HGY + 1].copy(),
        v_pref=H[..., HVPREF].copy(),
        heading=H[..., HHEAD].copy(),
        visible=H[..., HVIS] != 0,
    )
    return FullState(
        robot=robot,
        humans=humans,
        time=R[..., RTIME].copy(),
        steps=R[..., RSTEPS].astype(np.int64),
        time_step=float(world.cfg.time_step),
    )
