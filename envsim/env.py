"""The crowd-navigation gymnasium env (``envsim/CrowdNav-v0``); its class docstring is its spec."""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from envsim.events import (
    F_COLLISION,
    F_DISCOMFORT,
    F_GOAL,
    F_TIMEOUT,
    FLAG_NAMES,
    OUTCOME_COLLISION,
    OUTCOME_NAMES,
    OUTCOME_SUCCESS,
    OUTCOME_TIMEOUT,
)
from envsim.record import HumansState, RobotState, StepEvents, StepRecord
from envsim.scenarios import (
    CrowdNavConfig,
    FaplConfig,
    crowdnav_case_source,
    fapl_case_rng,
    generate_crowdnav,
    generate_fapl,
    make_config,
)
from envsim.state import FullState
from envsim.world import (
    HHEAD,
    HPX,
    HPY,
    HRAD,
    HVIS,
    HVX,
    HVY,
    RGX,
    RGY,
    RHEAD,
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
    full_state,
)

__all__ = ["CrowdEnv", "observation_space", "observation", "action_space", "RESET_OPTIONS"]

#: option keys ``reset`` understands
RESET_OPTIONS = ("case",)


def observation_space(humans: int) -> spaces.Dict:
    """The observation space for ``humans`` humans (see :class:`CrowdEnv`)."""
    # gymnasium's MultiBinary needs n >= 1; an empty int8 Box stands in for N = 0.
    mask = spaces.MultiBinary(humans) if humans else spaces.Box(0, 1, shape=(0,), dtype=np.int8)
    return spaces.Dict(
        {
            "robot": spaces.Box(-np.inf, np.inf, shape=(10,), dtype=np.float32),
            "humans": spaces.Box(-np.inf, np.inf, shape=(humans, 4), dtype=np.float32),
            "mask": mask,
        }
    )


def observation(robot: RobotState, humans: HumansState) -> dict[str, np.ndarray]:
    """The env's observation of a recorded state (a :class:`~envsim.record.StepRecord`'s
    ``robot`` and ``humans``, or a final state's), exactly as ``CrowdEnv`` computes it.

    ``robot`` (10,) float32 ``[vx, vy, v_max, v_min, px, py, radius, heading, gx, gy]``,
    ``humans`` (N, 4) float32 ``[px, py, cos(beta), sin(beta)]`` for visible humans and zeros
    for the others, ``mask`` (N,) int8 = the record's ``visible`` flags. The record holds the
    env's float64 state (heading and field of view included), so rounding the same numbers
    to float32 reproduces the env's observation bit for bit.
    """
    r = np.array(
        [
            robot.velocity[0],
            robot.velocity[1],
            robot.v_max,
            robot.v_min,
            robot.position[0],
            robot.position[1],
            robot.radius,
            robot.heading,
            robot.goal[0],
            robot.goal[1],
        ],
        dtype=np.float64,
    ).astype(np.float32)
    n = len(humans)
    h = np.zeros((n, 4), dtype=np.float32)
    mask = np.zeros(n, dtype=np.int8)
    for i in range(n):
        if humans.visible[i]:
            beta = humans.heading[i]
            # math.cos/sin (libm, float64), as the env's compiled kernel calls them.
            h[i] = (humans.position[i][0], humans.position[i][1], math.cos(beta), math.sin(beta))
            mask[i] = 1
    return {"robot": r, "humans": h, "mask": mask}


def action_space(v_max: float) -> spaces.Box:
    """``Box(-v_max, v_max, (2,), float32)``: a preferred velocity (vx, vy) in m/s."""
    return spaces.Box(-v_max, v_max, shape=(2,), dtype=np.float32)


def build_config(preset: str, humans: int | None, config, overrides: dict[str, Any]):
    """The scenario config from the constructor's arguments (shared with the vector env)."""
    if config is not None:
        if not isinstance(config, FaplConfig | CrowdNavConfig):
            raise ValueError(
                f"config must be a FaplConfig or CrowdNavConfig, got {type(config).__name__}"
            )
        if humans is not None:
            overrides = {**overrides, "humans": humans}
        return config.replace(**overrides) if overrides else config
    if humans is not None:
        overrides = {**overrides, "humans": humans}
    return make_config(preset, **overrides)


def check_case(case: Any) -> int:
    if isinstance(case, bool) or not isinstance(case, int | np.integer) or case < 0:
        raise ValueError(f"options['case'] must be a non-negative integer, got {case!r}")
    return int(case)


def start_for(cfg, case: int | None, rng: np.random.Generator):
    """(start state, episode generator) for a reset: a test case or a draw from ``rng``.

    The episode generator is what later draws in the episode (fapl's regoal pools) use:
    the case's own generator for a test case, so a case replays identically whatever
    happened before it.
    """
    if isinstance(cfg, CrowdNavConfig):
        source = crowdnav_case_source(case) if case is not None else rng
        return generate_crowdnav(cfg, source), rng
    ep_rng = fapl_case_rng(case) if case is not None else rng
    return generate_fapl(cfg, ep_rng), ep_rng


def make_info(world: World, b: int, case: int) -> dict[str, Any]:
    """The info dict of world ``b`` after a step (plain Python scalars)."""
    flags = world.flags[b]
    info = {name: bool(flags[j]) for j, name in enumerate(FLAG_NAMES)}
    info["min_distance"] = float(world.min_distance[b])
    info["time"] = float(world.R[b, RTIME])
    info["steps"] = int(world.R[b, RSTEPS])
    info["outcome"] = OUTCOME_NAMES[int(world.outcome[b])]
    info["case"] = case
    return info


class CrowdEnv(gym.Env):
    """A robot crossing a crowd of ORCA humans (gymnasium 1.x API), id ``envsim/CrowdNav-v0``.

    Construction::

        env = gymnasium.make("envsim/CrowdNav-v0", preset="fapl", humans=10)
        env = CrowdEnv(preset="crowdnav", humans=5)
        env = CrowdEnv(preset="fapl", humans=7, time_limit=40.0, fov=math.radians(120))

    ``preset`` is ``"fapl"`` (default) or ``"crowdnav"``; ``humans`` (N >= 0) defaults to 5;
    any other keyword is a field of the preset's config class
    (:class:`envsim.scenarios.FaplConfig` / :class:`~envsim.scenarios.CrowdNavConfig`,
    whose docstrings list every default); or pass a ready ``config=``. Unknown presets,
    unknown fields and invalid values (e.g. negative counts) raise ``ValueError``.

    Presets
    -------
    ``fapl`` -- the paper's setting (IROS 2022, Sec. IV): 22 m x 20 m arena centred at the
    origin; holonomic; dt 0.25 s; the robot (radius 0.3 m, v_max 1 m/s) starts at
    ``(U(-2, 2), -9)`` with its goal at ``(U(-2, 2), 9)`` (about 18 m); N humans with
    preferred speed ~ N(1, 0.1) clipped to [0.5, 1.5] m/s and radius ~ N(0.3, 0.03)
    clipped to [0.2, 0.4] m, starting uniformly in the arena (0.5 m inside its edges) at
    least 0.2 m (surface) from the robot's start, its goal and each other, walking by ORCA
    (neighbour distance 10 m, 10 neighbours, horizon 5 s) to uniform goals at least 4 m
    away and taking a new goal each time they reach one; they react only to each other
    (invisible robot); the robot sees the humans whose centres lie within its 90 deg
    field of view; time-out ``25 + N`` s (30/35/40 s for 5/10/15 humans).

    ``crowdnav`` -- vita-epfl/CrowdNav @ 20d6780 with its env.config defaults, exact:
    circle crossing (radius 4 m, every human's goal opposite its start, no new goals),
    robot from (0, -4) to (0, 4), radius 0.3 m and v_pref 1 m/s for all, CrowdNav's ORCA
    for the humans, invisible robot, CrowdNav's rules below; the robot sees all humans.

    Observation (``gymnasium.spaces.Dict``, fixed shapes for a given N)
    --------------------------------------------------------------------
    - ``"robot"``: ``Box(10,)`` float32 ``[vx, vy, v_max, v_min, px, py, radius, heading,
      gx, gy]`` (m/s, m, rad). ``heading`` is the direction of the robot's velocity, or
      towards its goal when its speed is <= ``still_speed`` (1 mm/s), in (-pi, pi].
    - ``"humans"``: ``Box(N, 4)`` float32, one row per human ``[px, py, cos(beta),
      sin(beta)]`` with ``beta`` the human's heading (same rule, towards its own goal when
      still); rows of humans outside the field of view are all zeros. The row order is
      fixed for the episode. Speeds and radii of humans are never observed.
    - ``"mask"``: ``MultiBinary(N)`` int8 (an empty int8 ``Box(0,)`` when N = 0), 1 =
      inside the field of view (visible). A human
      is visible when the angle between the robot's heading and the direction to its
      centre is at most fov/2 (a human at the robot's centre is visible); with fov = 2 pi
      every human is visible.

    Positions are in the arena frame, metres.

    Action
    ------
    ``Box(-v_max, v_max, (2,), float32)``: the robot's preferred velocity ``(vx, vy)`` in
    m/s, executed at once (holonomic). fapl scales an action whose norm exceeds v_max down
    to v_max (so the whole box is valid input); crowdnav applies it unchanged, as CrowdNav
    does (``clip_action`` overrides either). An action of the wrong shape or with NaN/inf
    raises ``ValueError``.

    Step (CrowdNav's order)
    -----------------------
    1. every human's new velocity by ORCA from the current state (humans only);
    2. ``d`` = the closest surface-to-surface robot-human distance during the step, along
       the relative motion segment (CrowdNav's rule; crowdnav uses the humans' velocities
       from before this step, as CrowdNav does, fapl the velocities they move with);
       collision if ``d < 0``; the goal is reached if ``|p + a dt - g| < radius``;
    3. reward and outcome (below); 4. everyone moves ``p += v dt``, time advances dt;
    5. fapl: each human whose centre is within its radius of its goal takes a new goal.

    Reward, episode end
    -------------------
    fapl (the paper's Eq. 1, in its order): collision -0.25; else if ``d < 0.2``:
    ``-0.1 + d/2`` (as ``(d - 0.2) * 0.5``); else if the goal is reached +1; else 0. The
    episode terminates on collision (outcome "collision") or on reaching the goal
    ("success", even when the step's reward was the danger penalty), and is truncated
    ("timeout") when the time after the step reaches the time limit without either.

    crowdnav (CrowdNav's ``step``): if the time at the *start* of the step is
    ``>= time_limit - 1`` (24 s): time-out, reward 0 (even if the robot also collides);
    else collision -0.25; else goal +1; else if ``d < 0.2``: ``(d - 0.2) * 0.5 * dt``;
    else 0. So time-outs happen at step 97, at 24.25 s.

    ``terminated`` = collision or success; ``truncated`` = time-out (learners should
    bootstrap through it).

    info (every step; plain Python scalars)
    ---------------------------------------
    ``collision``, ``goal``, ``timeout`` (bool): the step's outcome (at most one is True);
    ``discomfort`` (bool): ``d < 0.3`` (the paper's discomfort margin); ``danger`` (bool):
    ``d < 0.2`` (the reward's distance; CrowdNav's "Danger" steps are the non-final steps
    with ``danger``); ``min_distance`` (float, m): ``d`` (``inf`` with no humans, negative
    when overlapping); ``time`` (float, s) after the step; ``steps`` (int) taken;
    ``outcome``: "success" | "collision" | "timeout" | None; ``case``: the test case being
    run, or -1. ``reset`` returns the same keys with all events False, ``min_distance``
    the distance at the start, time 0 and steps 0.

    Start state and randomness
    --------------------------
    All randomness comes from ``reset(seed=...)`` through ``self.np_random`` (start states
    and fapl's new goals); same seed and actions -> the same episode bit for bit.
    ``reset(options={"case": k})`` runs test case k instead: for crowdnav CrowdNav's test
    case k (``numpy.random.RandomState(1000 + k)``, CrowdNav's exact draw order), for fapl
    the episode drawn from ``numpy.random.default_rng([2022, k])`` (its regoaling too).
    Test cases do not consume ``self.np_random``. Generators: ``envsim.scenarios``.

    Privileged access
    -----------------
    ``full_state()`` -> :class:`envsim.state.FullState` (copies); ``step_record`` ->
    :class:`envsim.record.StepRecord` of the last step (states at its start, the executed
    action, reward, events), None before the first step. ``render_mode="rgb_array"``
    draws the current state with the episode's trails (``envsim.render``).

    Version history
    ---------------
    v0: first version (fapl and crowdnav presets).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(
        self,
        preset: str = "fapl",
        humans: int | None = None,
        render_mode: str | None = None,
        config: FaplConfig | CrowdNavConfig | None = None,
        **overrides: Any,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self.config = build_config(preset, humans, config, overrides)
        self.preset = self.config.preset
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.config.time_step}
        self.humans = self.config.humans
        self.observation_space = observation_space(self.humans)
        self.action_space = action_space(self.config.robot_v_max)
        self._world = World(self.config, 1)
        self._sel = np.ones(1, dtype=np.bool_)
        self._act = np.zeros((1, 2))
        self._prev_h = np.zeros_like(self._world.H[0])
        self._prev_r = np.zeros_like(self._world.R[0])
        self._episode_rng: np.random.Generator | None = None
        self._case = -1
        self._started = False
        self._done = False
        self._stepped = False
        self._history: list[StepRecord] = []
        self._renderer = None

    # ---------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        case = None
        if options:
            if not isinstance(options, dict):
                raise ValueError(f"options must be a dict, got {type(options).__name__}")
            unknown = sorted(set(options) - set(RESET_OPTIONS))
            if unknown:
                raise ValueError(f"unknown reset option(s) {unknown}; known: {list(RESET_OPTIONS)}")
            if options.get("case") is not None:
                case = check_case(options["case"])
        start, self._episode_rng = start_for(self.config, case, self.np_random)
        self._world.load(0, start)
        self._case = -1 if case is None else case
        self._started = True
        self._done = False
        self._stepped = False
        self._history = []
        info = make_info(self._world, 0, self._case)
        return self._obs(), info

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode is over; call reset() before step()")
        ax, ay = _check_action(action)
        w = self._world
        if self.render_mode is not None:
            self._history.append(self._current_record())
        self._prev_h[...] = w.H[0]
        self._prev_r[...] = w.R[0]
        self._act[0, 0] = ax
        self._act[0, 1] = ay
        w.step(self._sel, self._act)
        if w.pool.shape[1] and w.pool_i[0] > w.pool.shape[1] - self.humans:
            w.refill_pool(0, self._episode_rng)
        self._stepped = True
        oc = int(w.outcome[0])
        terminated = oc in (OUTCOME_SUCCESS, OUTCOME_COLLISION)
        truncated = oc == OUTCOME_TIMEOUT
        self._done = terminated or truncated
        return self._obs(), float(w.reward[0]), terminated, truncated, make_info(w, 0, self._case)

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        if not self._started:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            from envsim.render import Renderer

            self._renderer = Renderer(self.config.arena_bounds, fov=self.config.fov)
        return self._renderer.draw(self._current_record(), trail=self._history)

    # ----------------------------------------------------------- privileged
    def full_state(self) -> FullState:
        """The current state, privileged (copies; see :mod:`envsim.state`)."""
        if not self._started:
            raise RuntimeError("call reset() before full_state()")
        return full_state(self._world, 0)

    @property
    def step_record(self) -> StepRecord | None:
        """The last step: states at its start, executed action, reward, events; None before
        the first step of an episode."""
        if not self._stepped:
            return None
        w = self._world
        return _record(self._prev_h, self._prev_r, w.action[0], float(w.reward[0]), _events(w))

    @property
    def episode_history(self) -> list[StepRecord]:
        """Records of the episode's steps so far (kept only with a render mode)."""
        return list(self._history)

    # -------------------------------------------------------------- helpers
    def _obs(self) -> dict[str, np.ndarray]:
        w = self._world
        return {
            "robot": w.obs_robot[0].copy(),
            "humans": w.obs_humans[0].copy(),
            "mask": w.mask[0].copy(),
        }

    def _current_record(self) -> StepRecord:
        """The current state as a record (with the last step's action, reward, events)."""
        w = self._world
        if self._stepped:
            return _record(w.H[0], w.R[0], w.action[0], float(w.reward[0]), _events(w))
        return _record(
            w.H[0], w.R[0], (0.0, 0.0), 0.0, StepEvents(min_distance=float(w.min_distance[0]))
        )


def _check_action(action) -> tuple[float, float]:
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"action must be 2 numbers (vx, vy) in m/s, got {action!r}") from None
    if a.shape != (2,):
        raise ValueError(f"action must have shape (2,), got shape {a.shape}: {action!r}")
    ax = float(a[0])
    ay = float(a[1])
    if not (math.isfinite(ax) and math.isfinite(ay)):
        raise ValueError(f"action must be finite, got {[ax, ay]}")
    return ax, ay


def _events(w: World, b: int = 0) -> StepEvents:
    f = w.flags[b]
    return StepEvents(
        collision=bool(f[F_COLLISION]),
        goal=bool(f[F_GOAL]),
        timeout=bool(f[F_TIMEOUT]),
        discomfort=bool(f[F_DISCOMFORT]),
        min_distance=float(w.min_distance[b]),
    )


def _record(h: np.ndarray, r: np.ndarray, action, reward: float, events: StepEvents) -> StepRecord:
    """A StepRecord from one world's packed state rows ``h`` (N, 10) and ``r`` (12,)."""
    robot = RobotState(
        position=(float(r[RPX]), float(r[RPY])),
        velocity=(float(r[RVX]), float(r[RVY])),
        radius=float(r[RRAD]),
        heading=float(r[RHEAD]),
        goal=(float(r[RGX]), float(r[RGY])),
        v_max=float(r[RVMAX]),
        v_min=float(r[RVMIN]),
    )
    humans = HumansState(
        position=[tuple(p) for p in h[:, HPX : HPY + 1].tolist()],
        velocity=[tuple(v) for v in h[:, HVX : HVY + 1].tolist()],
        radius=h[:, HRAD].tolist(),
        heading=h[:, HHEAD].tolist(),
        visible=(h[:, HVIS] != 0).tolist(),
    )
    return StepRecord(
        step=int(r[RSTEPS]),
        t=float(r[RTIME]),
        robot=robot,
        humans=humans,
        action=(float(action[0]), float(action[1])),
        reward=reward,
        events=events,
    )
