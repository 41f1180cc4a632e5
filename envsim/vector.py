"""``CrowdVectorEnv``: B crowd worlds stepped together by one batched kernel call.

A ``gymnasium.vector.VectorEnv`` whose sub-environments are the rows of one
:class:`envsim.world.World`: each ``step`` runs ORCA for the humans of all B worlds in one
call and the robot/event/observation update in the same compiled kernel; Python only does
bookkeeping (checking the actions, resetting finished worlds, building the info arrays).

Equivalence. World ``i`` behaves exactly like ``CrowdEnv`` reset with seed ``seed + i``
(or the i-th seed of a list) and driven with the same actions, bit for bit: the same
kernel, the same generator per world (``gymnasium.utils.seeding.np_random``), the same
draw order. Later resets continue each world's generator, as ``CrowdEnv.reset()`` without
a seed does.

Autoreset: gymnasium's NEXT_STEP mode (``metadata["autoreset_mode"]``). The step that ends
a world's episode returns its final observation with ``terminated``/``truncated`` set; on
the next ``step`` that world ignores its action, is reset, and returns the first
observation of its new episode with reward 0, ``terminated = truncated = False`` and the
reset info (events False, time 0, steps 0).

Test cases: ``reset(options={"cases": [k0, k1, ...]})`` queues test cases (see
``CrowdEnv``'s ``options={"case": k}``); the initial reset gives worlds 0, 1, ... the first
cases, and every later (auto)reset takes the next one in world-index order. When the
queue is empty, worlds draw random episodes from their generators. ``info["case"]`` tells
which case an episode runs (-1: random).

Observations: ``Dict(robot (B, 10) float32, humans (B, N, 4) float32, mask (B, N) int8)``
(the single env's layout with a leading batch axis; arrays are fresh copies). Rewards
float64 (B,), terminations/truncations bool (B,). info: a dict of (B,) arrays with the
single env's keys (``outcome`` an object array of str/None) plus gymnasium's ``_key``
masks (all True: every world reports every key).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from envsim.env import action_space, build_config, check_case, observation_space, start_for
from envsim.events import (
    FLAG_NAMES,
    OUTCOME_COLLISION,
    OUTCOME_NAMES,
    OUTCOME_SUCCESS,
    OUTCOME_TIMEOUT,
)
from envsim.scenarios import CrowdNavConfig, FaplConfig
from envsim.state import FullState
from envsim.world import RSTEPS, RTIME, World, full_state

__all__ = ["CrowdVectorEnv", "VECTOR_RESET_OPTIONS"]

#: option keys ``CrowdVectorEnv.reset`` understands
VECTOR_RESET_OPTIONS = ("cases",)

_OUTCOMES = np.array(OUTCOME_NAMES, dtype=object)


class CrowdVectorEnv(VectorEnv):
    """``num_envs`` crowd worlds of one preset, stepped in one batched call.

    Args:
        num_envs: B >= 1.
        preset, humans, config, **overrides: as for :class:`envsim.env.CrowdEnv`.
        seed: default seed of the first ``reset`` (used when it gets no seed): world i is
            seeded with ``seed + i``.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int,
        preset: str = "fapl",
        humans: int | None = None,
        *,
        seed: int | None = None,
        config: FaplConfig | CrowdNavConfig | None = None,
        **overrides: Any,
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, int | np.integer) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int | np.integer)):
            raise ValueError(f"seed must be an integer or None, got {seed!r}")
        self.config = build_config(preset, humans, config, overrides)
        self.preset = self.config.preset
        self.num_envs = int(num_envs)
        self.humans = self.config.humans
        self.render_mode = None
        self.single_observation_space = observation_space(self.humans)
        self.single_action_space = action_space(self.config.robot_v_max)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._default_seed = None if seed is None else int(seed)
        self._world = World(self.config, self.num_envs)
        b = self.num_envs
        self._rngs: list[np.random.Generator] | None = None
        self._episode_rngs: list[np.random.Generator | None] = [None] * b
        self._seeds: list[int | None] = [None] * b
        self._cases = np.full(b, -1, dtype=np.int64)
        self._queue: deque[int] = deque()
        self._autoreset = np.zeros(b, dtype=np.bool_)
        self._actions = np.zeros((b, 2))
        self._started = False

    # --------------------------------------------------------------- gym API
    def reset(
        self,
        *,
        seed: int | list[int | None] | None = None,
        options: dict[str, Any] | None = None,
    ):
        b = self.num_envs
        if seed is None and not self._started:
            seed = self._default_seed
        if seed is None:
            seeds: list[int | None] = [None] * b
        elif isinstance(seed, int | np.integer) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(b)]
        elif isinstance(seed, list | tuple):
            if len(seed) != b:
                raise ValueError(f"seed list must have num_envs={b} entries, got {len(seed)}")
            seeds = list(seed)
        else:
            raise ValueError(f"seed must be None, an int or a list of {b} ints, got {seed!r}")
        if self._rngs is None:
            self._rngs = [None] * b  # type: ignore[list-item]
        for i, s in enumerate(seeds):
            if s is not None or self._rngs[i] is None:
                self._rngs[i], self._seeds[i] = seeding.np_random(s)

        self._queue = deque()
        if options:
            if not isinstance(options, dict):
                raise ValueError(f"options must be a dict, got {type(options).__name__}")
            unknown = sorted(set(options) - set(VECTOR_RESET_OPTIONS))
            if unknown:
                raise ValueError(
                    f"unknown reset option(s) {unknown}; known: {list(VECTOR_RESET_OPTIONS)}"
                )
            cases = options.get("cases")
            if cases is not None:
                try:
                    cases = list(cases)
                except TypeError:
                    raise ValueError(
                        f"options['cases'] must be a sequence of case indices, got {cases!r}"
                    ) from None
                self._queue = deque(check_case(c) for c in cases)

        for i in range(b):
            self._reset_world(i)
        self._autoreset[:] = False
        self._started = True
        return self._obs(), self._infos()

    def step(self, actions):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        a = self._check_actions(actions)
        w = self._world
        resetting = self._autoreset.copy()
        sel = ~resetting
        w.step(sel, a)
        for i in w.pool_low():
            if sel[i]:
                w.refill_pool(int(i), self._episode_rngs[i])
        for i in np.flatnonzero(resetting):
            self._reset_world(int(i))
        oc = w.outcome
        rewards = w.reward.copy()
        terminated = ((oc == OUTCOME_SUCCESS) | (oc == OUTCOME_COLLISION)) & sel
        truncated = (oc == OUTCOME_TIMEOUT) & sel
        self._autoreset = terminated | truncated
        return self._obs(), rewards, terminated, truncated, self._infos()

    def close_extras(self, **kwargs: Any) -> None:
        self._started = False

    @property
    def np_random_seed(self) -> tuple[int | None, ...]:
        """The seeds of the worlds' generators (-1 / None when not seeded by an int)."""
        return tuple(self._seeds)

    @property
    def np_random(self) -> tuple[np.random.Generator, ...]:
        """The worlds' generators."""
        if self._rngs is None:
            raise RuntimeError("call reset() first")
        return tuple(self._rngs)

    # ------------------------------------------------------------ privileged
    def full_state(self) -> FullState:
        """The current state of all worlds, batched (copies; see :mod:`envsim.state`)."""
        if not self._started:
            raise RuntimeError("call reset() before full_state()")
        return full_state(self._world)

    @property
    def autoreset_pending(self) -> np.ndarray:
        """(B,) bool: worlds whose episode ended at the last step (reset on the next step)."""
        return self._autoreset.copy()

    # --------------------------------------------------------------- helpers
    def _reset_world(self, i: int) -> None:
        case = self._queue.popleft() if self._queue else None
        start, self._episode_rngs[i] = start_for(self.config, case, self._rngs[i])
        self._world.load(i, start)
        self._cases[i] = -1 if case is None else case

    def _check_actions(self, actions) -> np.ndarray:
        try:
            a = np.asarray(actions, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(
                f"actions must be a ({self.num_envs}, 2) array of m/s, got {actions!r}"
            ) from None
        if a.shape != (self.num_envs, 2):
            raise ValueError(f"actions must have shape ({self.num_envs}, 2), got {a.shape}")
        finite = np.isfinite(a).all(axis=1)
        if not finite.all():
            i = int(np.flatnonzero(~finite)[0])
            raise ValueError(f"actions must be finite, got {a[i].tolist()} for env {i}")
        return np.ascontiguousarray(a)

    def _obs(self) -> dict[str, np.ndarray]:
        w = self._world
        return {"robot": w.obs_robot.copy(), "humans": w.obs_humans.copy(), "mask": w.mask.copy()}

    def _infos(self) -> dict[str, np.ndarray]:
        w = self._world
        flags = w.flags.T.copy()  # one copy; each key gets a row of it
        info: dict[str, np.ndarray] = {name: flags[j] for j, name in enumerate(FLAG_NAMES)}
        info["min_distance"] = w.min_distance.copy()
        info["time"] = w.R[:, RTIME].copy()
        info["steps"] = w.R[:, RSTEPS].astype(np.int64)
        info["outcome"] = _OUTCOMES[w.outcome]
        info["case"] = self._cases.copy()
        present = np.ones(self.num_envs, dtype=np.bool_)
        for key in list(info):
            info["_" + key] = present
        return info
