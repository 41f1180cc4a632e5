"""Segments to label, rolled out from robot behaviours of mixed quality.

Preference learning needs pairs of segments whose quality differs in every respect the
raters care about: some reach the goal and some wander, some brush past or hit humans and
some keep their distance, some move smoothly and some jerk. :func:`rollout_segments` drives
the fapl preset (5 humans by default) with a mix of scripted behaviours (:data:`BEHAVIOURS`)
and cuts each episode into fixed-length segments of step records (the paper's 35 steps,
about 9 s at 0.25 s per step), which is what a rater replays and what the reward model
scores.

Behaviours (each a :class:`envsim.evaluate.EvalPolicy`):

    orca            CrowdNav's ORCA robot avoiding the humans inside its 90 deg field of view
    orca-full       the same, seeing every human (privileged)
    expert          the scripted comfortable expert (ORCA with a 0.3 m comfort margin,
                    smoothed velocity; :mod:`trainer.expert`)
    straight        full speed to the goal, blind to the humans
    random          a uniformly random velocity in the disc of radius v_max every step
    noisy-orca      ORCA, but with probability 0.3 a step takes a random velocity instead
    noisy-straight  straight plus Gaussian noise (0.3 m/s per axis) on the velocity
    stop-go         straight, but every step with probability 0.15 it brakes to a halt
                    that lasts 2-6 steps (abrupt stops)

Cutting. An episode of T steps gives ``T // length`` non-overlapping segments aligned to
its *end*: the last one ends with the episode's last step, so a collision or an arrival is
always inside a segment (episodes end at either). Episodes shorter than ``length`` give
none. Segments hold :class:`envsim.record.StepRecord`\\ s and are
:class:`server.store.segment.Segment`\\ s (source ``"temporary"``: rollouts kept only to be
labelled), ready for the segment store; their ids read ``<run>/<behaviour>/ep<k>/<start>``.

Features. :class:`SegmentSet` carries beside the segments what the reward model reads: the
flat observation of every step (:class:`trainer.obs.ObsSpec` layout; the env's observation
at the start of the step, equal to ``envsim.env.observation`` of its record) and the
action, float32.

Reproducibility: everything is drawn from the ``numpy.random.Generator`` passed in; the same
generator state gives the same segments bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from envsim.demonstration import records_of_step
from envsim.evaluate import EvalPolicy, make_policy
from envsim.scenarios import CrowdNavConfig, FaplConfig
from envsim.state import FullState
from server.store.segment import Segment
from trainer.obs import GX, GY, PX, PY, VX, VY, ObsSpec

__all__ = [
    "SEGMENT_LENGTH",
    "BEHAVIOURS",
    "SegmentSet",
    "rollout_segments",
    "cut_windows",
    "EVENT_FEATURES",
    "event_features",
    "INTRUSION_MARGIN",
    "INPUTS",
    "input_width",
    "input_rows",
]

#: The paper's segment length, in steps.
SEGMENT_LENGTH = 35

Config = FaplConfig | CrowdNavConfig


class _Mixture:
    """``base`` with, per step and world, probability ``p_random`` of a random velocity,
    Gaussian noise ``noise`` (m/s per axis), and probability ``p_stop`` of starting a halt of
    2-6 steps. Actions are clipped to the disc of radius v_max (what the env executes)."""

    def __init__(
        self,
        base: EvalPolicy,
        seed: int,
        *,
        p_random: float = 0.0,
        noise: float = 0.0,
        p_stop: float = 0.0,
    ) -> None:
        self._base = base
        self._seed = seed
        self._p_random, self._noise, self._p_stop = p_random, noise, p_stop
        self._rngs: dict[int, np.random.Generator] = {}
        self._halt: dict[int, int] = {}

    def start(self, slot: int, case: int) -> None:
        self._base.start(slot, case)
        self._rngs[slot] = np.random.default_rng([self._seed, case])
        self._halt[slot] = 0

    def __call__(self, obs: dict[str, np.ndarray], state: FullState) -> np.ndarray:
        out = np.array(self._base(obs, state), dtype=np.float64)
        v_max = np.asarray(state.robot.v_pref, dtype=np.float64)
        for b, rng in self._rngs.items():
            # a fixed number of draws per step, whatever the knobs: the stream never shifts
            u_rand, angle, radius, u_stop, halt_len = rng.random(5)
            gauss = rng.standard_normal(2)
            if self._halt[b] > 0:
                self._halt[b] -= 1
                out[b] = 0.0
                continue
            if u_stop < self._p_stop:
                self._halt[b] = 1 + int(halt_len * 5)  # 2-6 steps counting this one
                out[b] = 0.0
                continue
            if u_rand < self._p_random:
                speed = v_max[b] * math.sqrt(radius)
                out[b] = (
                    speed * math.cos(2 * math.pi * angle),
                    speed * math.sin(2 * math.pi * angle),
                )
            out[b] += self._noise * gauss
        speed = np.hypot(out[:, 0], out[:, 1])
        scale = np.where(speed > v_max, v_max / np.maximum(speed, 1e-12), 1.0)
        return (out * scale[:, None]).astype(np.float32)


def _expert(cfg: Config, seed: int, num_worlds: int) -> EvalPolicy:
    from trainer.expert import ScriptedExpert

    return ScriptedExpert(num_worlds=num_worlds)


def _named(name: str) -> Callable[[Config, int, int], EvalPolicy]:
    return lambda cfg, seed, num_worlds: make_policy(name, cfg, seed)


def _mixed(base: str, **knobs: float) -> Callable[[Config, int, int], EvalPolicy]:
    return lambda cfg, seed, num_worlds: _Mixture(make_policy(base, cfg, seed), seed, **knobs)


#: Behaviour name -> factory(config, seed, num_worlds) (see the module docstring).
BEHAVIOURS: dict[str, Callable[[Config, int, int], EvalPolicy]] = {
    "orca": _named("orca"),
    "orca-full": _named("orca-full"),
    "expert": _expert,
    "straight": _named("straight"),
    "random": _named("random"),
    "noisy-orca": _mixed("orca", p_random=0.3),
    "noisy-straight": _mixed("straight", noise=0.3),
    "stop-go": _mixed("straight", p_stop=0.15),
}


@dataclass(frozen=True)
class SegmentSet:
    """Segments and the reward model's inputs for each of their steps.

    ``segments``: S segments of ``length`` steps; ``obs`` (S, L, D) float32 flat
    observations; ``actions`` (S, L, 2) float32 m/s; ``behaviour`` (S,) int index into
    ``behaviours``.
    """

    segments: tuple[Segment, ...]
    obs: np.ndarray
    actions: np.ndarray
    behaviour: np.ndarray
    behaviours: tuple[str, ...]

    def __post_init__(self) -> None:
        s = len(self.segments)
        if self.obs.shape[0] != s or self.actions.shape[:2] != self.obs.shape[:2]:
            raise ValueError(
                f"obs {self.obs.shape} and actions {self.actions.shape} do not match {s} segments"
            )
        if self.behaviour.shape != (s,):
            raise ValueError(f"behaviour must have shape ({s},), got {self.behaviour.shape}")

    def __len__(self) -> int:
        return len(self.segments)

    @property
    def length(self) -> int:
        return int(self.obs.shape[1])

    def features(self, *, inputs: str = "observation") -> np.ndarray:
        """(S, L, W + 2) float32: the reward model's input rows of ``inputs``
        (:func:`input_rows`: the observation, :data:`EVENT_FEATURES` or both), then the action."""
        s, length = len(self), self.length
        if inputs == "observation":
            return np.concatenate([self.obs, self.actions], axis=-1)
        if inputs not in INPUTS:
            raise ValueError(f"inputs must be one of {list(INPUTS)}, got {inputs!r}")
        ev = self.event_features()
        parts = [ev] if inputs == "events" else [self.obs, ev]
        return np.concatenate([*parts, self.actions], axis=-1).reshape(s, length, -1)

    def event_features(self) -> np.ndarray:
        """(S, L, 6) float32: the per-step inputs :func:`event_features` of every step (from
        the segment's events and the rows' observation and action)."""
        out = np.empty((len(self), self.length, len(EVENT_FEATURES)), dtype=np.float32)
        for k, seg in enumerate(self.segments):
            a = seg.arrays()
            out[k] = event_features(
                self.obs[k], self.actions[k], a.collision, a.goal, a.min_distance
            )
        return out

    def subset(self, idx: Sequence[int] | np.ndarray) -> SegmentSet:
        idx = np.asarray(idx, dtype=np.int64)
        return SegmentSet(
            tuple(self.segments[i] for i in idx),
            self.obs[idx],
            self.actions[idx],
            self.behaviour[idx],
            self.behaviours,
        )

    @property
    def collided(self) -> np.ndarray:
        """(S,) bool: some step of the segment is a collision."""
        return np.array([s.meta.stats.collisions > 0 for s in self.segments], dtype=bool)


#: The per-step inputs :func:`event_features` computes (:meth:`SegmentSet.features` and
#: :func:`trainer.preference.learn.inputs_reward_fn` from a buffer row): what a person sees in
#: the replay, made explicit from what a buffer row stores (its events and observation).
EVENT_FEATURES = ("collision", "goal", "min_distance", "intrusion", "goal_speed", "speed_change")

#: What the reward model may read of a step (``TrainConfig.reward_inputs``): "events" the
#: :data:`EVENT_FEATURES`, "observation+events" the flat observation and them,
#: "observation" the flat observation (masked to the field of view); the action always.
INPUTS = ("events", "observation+events", "observation")


def input_width(inputs: str, obs_dim: int) -> int:
    """Width of :func:`input_rows` (the action not counted) for a flat observation of obs_dim."""
    widths = {"events": 0, "observation+events": obs_dim, "observation": obs_dim}
    if inputs not in widths:
        raise ValueError(f"inputs must be one of {list(INPUTS)}, got {inputs!r}")
    return widths[inputs] + (len(EVENT_FEATURES) if "events" in inputs else 0)


def input_rows(
    inputs: str,
    obs: np.ndarray,
    actions: np.ndarray,
    collision: np.ndarray,
    goal: np.ndarray,
    min_distance: np.ndarray,
) -> np.ndarray:
    """The reward model's "observation" part of n rows for ``inputs`` (:data:`INPUTS`), from
    what a buffer row stores: (n, :func:`input_width`) float32 (the action goes after it)."""
    if inputs == "observation":
        return np.asarray(obs, dtype=np.float32)
    input_width(inputs, 0)  # refuses unknown ones
    ev = event_features(obs, actions, collision, goal, min_distance)
    return ev if inputs == "events" else np.concatenate([obs, ev], axis=1).astype(np.float32)


#: The comfort margin of the ``intrusion`` input, m (the paper's 0.3 m discomfort distance).
INTRUSION_MARGIN = 0.3


def event_features(
    obs: np.ndarray,
    actions: np.ndarray,
    collision: np.ndarray,
    goal: np.ndarray,
    min_distance: np.ndarray,
) -> np.ndarray:
    """(n, 6) float32 per-step inputs (:data:`EVENT_FEATURES`) of n rows:

    - ``collision``, ``goal``: the step's events as 0/1 (a person sees the touch, the arrival);
    - ``min_distance``: the step's closest surface distance to *any* human (the env's, over
      every human, in the field of view or not: the replay draws them all), clipped to
      [-0.5, 2] m (inf, no humans, becomes 2);
    - ``intrusion``: ``clip((0.3 - min_distance) / 0.3, 0, 1)``, how deep into the comfort
      margin;
    - ``goal_speed``: the action's velocity towards the goal, m/s (``a . (g - p) / |g - p|``
      from the observation's robot position and goal; progress per step over the time step);
    - ``speed_change``: ``|a - v|``, m/s, the action against the robot's velocity at the start
      of the step (the observation's vx, vy): an abrupt stop or turn is a large change.
    """
    o = np.asarray(obs, dtype=np.float64)
    a = np.asarray(actions, dtype=np.float64)
    d = np.clip(np.nan_to_num(np.asarray(min_distance, dtype=np.float64), posinf=2.0), -0.5, 2.0)
    intrusion = np.clip((INTRUSION_MARGIN - d) / INTRUSION_MARGIN, 0.0, 1.0)
    to_goal = o[:, [GX, GY]] - o[:, [PX, PY]]
    dist = np.hypot(to_goal[:, 0], to_goal[:, 1])
    goal_speed = (a * to_goal).sum(axis=1) / np.maximum(dist, 1e-6)
    speed_change = np.hypot(*(a - o[:, [VX, VY]]).T)
    return np.stack(
        [
            np.asarray(collision, dtype=np.float64),
            np.asarray(goal, dtype=np.float64),
            d,
            intrusion,
            goal_speed,
            speed_change,
        ],
        axis=-1,
    ).astype(np.float32)


def cut_windows(n_steps: int, length: int) -> list[int]:
    """Start indices of the end-aligned, non-overlapping windows of an n-step episode."""
    return [n_steps - length * (k + 1) for k in range(n_steps // length)][::-1]


def _check_positive(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


def rollout_segments(
    per_behaviour: int,
    rng: np.random.Generator,
    *,
    behaviours: Sequence[str] | None = None,
    humans: int = 5,
    preset: str = "fapl",
    length: int = SEGMENT_LENGTH,
    num_envs: int = 16,
    run: str = "pref",
    **overrides: Any,
) -> SegmentSet:
    """``per_behaviour`` segments of ``length`` steps from each behaviour, in behaviour order.

    Each behaviour runs random (seeded) episodes of ``preset`` with ``humans`` humans in a
    :class:`envsim.vector.CrowdVectorEnv` of ``num_envs`` worlds until it has produced enough
    segments (module docstring: cutting); the env seed and the behaviours' own randomness are
    drawn from ``rng``. ``overrides``: scenario config fields.
    """
    from envsim.vector import CrowdVectorEnv

    per_behaviour = _check_positive("per_behaviour", per_behaviour)
    length = _check_positive("length", length)
    num_envs = _check_positive("num_envs", num_envs)
    names = tuple(BEHAVIOURS) if behaviours is None else tuple(behaviours)
    unknown = [n for n in names if n not in BEHAVIOURS]
    if unknown or not names:
        raise ValueError(f"unknown behaviour(s) {unknown}; known: {list(BEHAVIOURS)}")
    segments: list[Segment] = []
    obs_rows: list[np.ndarray] = []
    act_rows: list[np.ndarray] = []
    which: list[int] = []
    for k, name in enumerate(names):
        env_seed, pol_seed = (int(x) for x in rng.integers(0, 2**31 - 1, size=2))
        venv = CrowdVectorEnv(num_envs=num_envs, preset=preset, humans=humans, **overrides)
        spec = ObsSpec(venv.humans)
        policy = BEHAVIOURS[name](venv.config, pol_seed, num_envs)
        records: list[list] = [[] for _ in range(num_envs)]
        obs_hist: list[list[np.ndarray]] = [[] for _ in range(num_envs)]
        act_hist: list[list[np.ndarray]] = [[] for _ in range(num_envs)]
        episode_of = np.arange(num_envs)
        next_episode = num_envs
        got = 0
        try:
            obs, _ = venv.reset(seed=env_seed)
            for i in range(num_envs):
                policy.start(i, int(episode_of[i]))
            while got < per_behaviour:
                state = venv.full_state()
                pending = venv.autoreset_pending
                actions = np.asarray(policy(obs, state), dtype=np.float32)
                flat = spec.flatten(obs)
                obs, rewards, term, trunc, info = venv.step(actions)
                for i in range(num_envs):
                    if pending[i]:  # this step reset world i: a new episode begins
                        episode_of[i] = next_episode
                        next_episode += 1
                        policy.start(i, int(episode_of[i]))
                        continue
                    # the step's batched state/info, made into a record only if kept
                    records[i].append((state, actions, rewards, info))
                    obs_hist[i].append(flat[i])
                    act_hist[i].append(actions[i])
                    if not (term[i] or trunc[i]):
                        continue
                    ep_records, ep_obs, ep_act = records[i], obs_hist[i], act_hist[i]
                    records[i], obs_hist[i], act_hist[i] = [], [], []
                    for start in cut_windows(len(ep_records), length):
                        if got == per_behaviour:
                            break
                        stop = start + length
                        segments.append(
                            Segment.build(
                                [
                                    records_of_step(st, i, a[i], r[i], inf)
                                    for st, a, r, inf in ep_records[start:stop]
                                ],
                                run=run,
                                episode=int(episode_of[i]),
                                source="temporary",
                                segment_id=f"{run}/{name}/ep{int(episode_of[i])}/{start}",
                                extra={"behaviour": name},
                            )
                        )
                        obs_rows.append(np.stack(ep_obs[start:stop]))
                        act_rows.append(np.stack(ep_act[start:stop]))
                        which.append(k)
                        got += 1
        finally:
            venv.close()
    return SegmentSet(
        tuple(segments),
        np.stack(obs_rows).astype(np.float32),
        np.stack(act_rows).astype(np.float32),
        np.asarray(which, dtype=np.int64),
        names,
    )
