"""Running a robot policy over the test cases of a scenario and measuring it (``fapl eval``).

Test cases. Case k of a scenario is a fixed episode, the same for every policy and run:

- ``crowdnav``: CrowdNav's test case k (``numpy.random.RandomState(1000 + k)`` with
  CrowdNav's draw order), so ``--episodes 500`` is CrowdNav's 500-case test set;
- ``fapl``: the episode drawn from ``numpy.random.default_rng([2022, k])`` (start state and
  every later new goal of the humans). No integer ``reset(seed=...)`` produces that stream,
  so training on seeded resets never sees a test case.

Cases ``first_case .. first_case + episodes - 1`` are run (500 unseen cases in the paper).
All cases run in a :class:`envsim.vector.CrowdVectorEnv` of ``num_envs`` worlds stepped
together; each case depends only on its index (and, for a random policy, on ``seed`` and
the index), so the results do not depend on ``num_envs``.

Policies (:data:`POLICIES`, extensible with :func:`register_policy`): a factory
``factory(config, seed) -> EvalPolicy`` where an :class:`EvalPolicy` maps the batched
observation and privileged :class:`~envsim.state.FullState` to (B, 2) actions in m/s.

- ``orca``: CrowdNav's ORCA robot (``envsim.policies.OrcaRobotPolicy``, safety space 0)
  that avoids the humans its sensor reports: all of them in crowdnav (360 deg; this is
  CrowdNav's ORCA baseline exactly), those inside the 90 deg field of view in fapl;
- ``orca-full``: the same, seeing every human whatever the field of view (privileged);
- ``straight``: heads for the goal at full speed and ignores the humans;
- ``random``: a uniformly random velocity in the disc of radius v_max each step, from
  ``numpy.random.default_rng([seed, case])``.

Per-episode quantities are those of :mod:`envsim.metrics` (positions from the privileged
state, float64) plus ``danger_steps`` (CrowdNav's "danger" count: non-final steps with a
human closer than 0.2 m) and ``return`` (undiscounted sum of the env's rewards).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from envsim.metrics import EpisodeResult, bootstrap_intervals, episode_result, summarize
from envsim.scenarios import PRESETS, CrowdNavConfig, FaplConfig, make_config
from envsim.state import FullState

__all__ = [
    "POLICIES",
    "EvalPolicy",
    "EvalReport",
    "register_policy",
    "make_policy",
    "evaluate",
]


class EvalPolicy(Protocol):
    """A batched robot policy for evaluation.

    ``start(slot, case)`` is called when world ``slot`` begins test case ``case`` (for
    per-episode state or randomness); ``__call__(obs, state)`` gets the vector env's batched
    observation dict and :class:`FullState` and returns actions, shape (B, 2), m/s.
    """

    def start(self, slot: int, case: int) -> None: ...

    def __call__(self, obs: dict[str, np.ndarray], state: FullState) -> np.ndarray: ...


PolicyFactory = Callable[[FaplConfig | CrowdNavConfig, int], EvalPolicy]


class _Orca:
    def __init__(self, cfg: FaplConfig | CrowdNavConfig, seed: int, *, full: bool) -> None:
        from envsim.policies import OrcaRobotPolicy

        limited = cfg.fov < 2 * math.pi
        self._policy = OrcaRobotPolicy(visible_only=limited and not full)

    def start(self, slot: int, case: int) -> None:
        pass

    def __call__(self, obs: dict[str, np.ndarray], state: FullState) -> np.ndarray:
        return self._policy(state)


class _Straight:
    """Full speed towards the goal (slowing within one step of it), humans ignored."""

    def __init__(self, cfg: FaplConfig | CrowdNavConfig, seed: int) -> None:
        self._dt = cfg.time_step

    def start(self, slot: int, case: int) -> None:
        pass

    def __call__(self, obs: dict[str, np.ndarray], state: FullState) -> np.ndarray:
        r = state.robot
        delta = r.goal - r.position
        dist = np.hypot(delta[:, 0], delta[:, 1])
        speed = np.minimum(r.v_pref, dist / self._dt)
        scale = np.divide(speed, dist, out=np.zeros_like(dist), where=dist > 0)
        return (delta * scale[:, None]).astype(np.float32)


class _Random:
    """A uniform random velocity in the disc of radius v_max, per-case generators."""

    def __init__(self, cfg: FaplConfig | CrowdNavConfig, seed: int) -> None:
        self._seed = int(seed)
        self._rngs: dict[int, np.random.Generator] = {}

    def start(self, slot: int, case: int) -> None:
        self._rngs[slot] = np.random.default_rng([self._seed, case])

    def __call__(self, obs: dict[str, np.ndarray], state: FullState) -> np.ndarray:
        v_max = state.robot.v_pref
        out = np.zeros((len(v_max), 2), dtype=np.float32)
        for b, rng in self._rngs.items():
            angle, u = rng.random(2)
            speed = v_max[b] * math.sqrt(u)  # sqrt: uniform over the disc's area
            out[b] = (speed * math.cos(2 * math.pi * angle), speed * math.sin(2 * math.pi * angle))
        return out


POLICIES: dict[str, PolicyFactory] = {
    "orca": lambda cfg, seed: _Orca(cfg, seed, full=False),
    "orca-full": lambda cfg, seed: _Orca(cfg, seed, full=True),
    "straight": _Straight,
    "random": _Random,
}


def register_policy(name: str, factory: PolicyFactory) -> None:
    """Add a policy to :data:`POLICIES` (and so to ``fapl eval --policy``)."""
    if not isinstance(name, str) or not name or name in POLICIES:
        raise ValueError(f"policy name must be a new non-empty string, got {name!r}")
    if not callable(factory):
        raise ValueError(f"factory must be callable, got {factory!r}")
    POLICIES[name] = factory


def make_policy(name: str, cfg: FaplConfig | CrowdNavConfig, seed: int = 0) -> EvalPolicy:
    """The registered policy ``name`` for scenario config ``cfg``."""
    if name not in POLICIES:
        raise ValueError(f"unknown policy {name!r}; known: {sorted(POLICIES)}")
    return POLICIES[name](cfg, seed)


@dataclass
class EvalReport:
    """What :func:`evaluate` measured: settings, per-episode results and extras, summary."""

    settings: dict[str, Any]
    results: list[EpisodeResult]
    extras: list[dict[str, Any]] = field(default_factory=list)

    @property
    def metrics(self) -> dict[str, Any]:
        """:func:`envsim.metrics.summarize` of the results, plus the mean return."""
        m = summarize(self.results)
        m["mean_return"] = math.fsum(e["return"] for e in self.extras) / len(self.extras)
        return m

    @property
    def intervals(self) -> dict[str, list[float] | None]:
        """95% percentile-bootstrap intervals of the main metrics
        (:func:`envsim.metrics.bootstrap_intervals`, reproducible)."""
        return bootstrap_intervals(self.results)

    def to_json(self) -> dict[str, Any]:
        """``{"settings", "metrics", "intervals": {metric: [lo, hi] | null}, "episodes":
        [one record per episode, case order]}``."""
        return {
            "settings": self.settings,
            "metrics": self.metrics,
            "intervals": self.intervals,
            "episodes": [r.to_json() | e for r, e in zip(self.results, self.extras, strict=True)],
        }


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def evaluate(
    preset: str,
    policy: str | EvalPolicy,
    humans: int,
    episodes: int,
    *,
    first_case: int = 0,
    seed: int = 0,
    num_envs: int = 64,
    progress: bool = False,
    **overrides: Any,
) -> EvalReport:
    """Run ``policy`` on test cases ``first_case ..`` of ``preset`` and measure it.

    ``preset``: a name in :data:`envsim.scenarios.PRESETS`; ``policy``: a name in :data:`POLICIES` or an
    :class:`EvalPolicy`; ``humans`` N >= 0; ``episodes`` K >= 1; ``seed``: the policy's own
    randomness (only "random" uses it); ``num_envs``: worlds stepped together (at most K
    are used); ``progress``: a tqdm bar on stderr; ``overrides``: scenario config fields.
    Bad values raise ValueError naming them.
    """
    if preset not in PRESETS:
        raise ValueError(f"unknown scenario preset {preset!r}; known: {list(PRESETS)}")
    humans = _check_int("humans", humans, 0)
    episodes = _check_int("episodes", episodes, 1)
    first_case = _check_int("first_case", first_case, 0)
    seed = _check_int("seed", seed, 0)
    num_envs = _check_int("num_envs", num_envs, 1)
    cfg = make_config(preset, humans=humans, **overrides)
    if isinstance(policy, str):
        policy_name = policy
        pol = make_policy(policy, cfg, seed)
    else:
        policy_name = type(policy).__name__
        pol = policy

    from envsim.vector import CrowdVectorEnv

    b = min(num_envs, episodes)
    venv = CrowdVectorEnv(num_envs=b, config=cfg)
    cases = list(range(first_case, first_case + episodes))
    dt = cfg.time_step
    # one row per world: enough room for the longest possible episode
    t_max = int(math.ceil(cfg.effective_time_limit / dt)) + 2
    pos = np.zeros((b, t_max + 1, 2))
    md = np.zeros((b, t_max))
    disc = np.zeros((b, t_max), dtype=np.bool_)
    danger = np.zeros(b, dtype=np.int64)
    ret = np.zeros(b)
    t = np.zeros(b, dtype=np.int64)  # steps taken in the current episode
    case_of = np.full(b, -1, dtype=np.int64)  # -1: the world runs no test case
    done_results: dict[int, tuple[EpisodeResult, dict[str, Any]]] = {}

    def begin(slots: np.ndarray, info: dict[str, np.ndarray], state: FullState) -> None:
        for i in slots:
            case_of[i] = info["case"][i]
            t[i] = 0
            danger[i] = 0
            ret[i] = 0.0
            pos[i, 0] = state.robot.position[i]
            if case_of[i] >= 0:
                pol.start(int(i), int(case_of[i]))

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=episodes,
            desc=f"{preset} {policy_name} N={humans}",
            unit="ep",
            file=sys.stderr,
            dynamic_ncols=True,
        )
    try:
        obs, info = venv.reset(seed=seed, options={"cases": cases})
        state = venv.full_state()
        begin(np.arange(b), info, state)
        while len(done_results) < episodes:
            pending = venv.autoreset_pending
            actions = np.asarray(pol(obs, state), dtype=np.float64)
            if actions.shape != (b, 2):
                raise ValueError(
                    f"policy {policy_name!r} returned shape {actions.shape}, expected ({b}, 2)"
                )
            obs, rewards, term, trunc, info = venv.step(actions)
            state = venv.full_state()
            if pending.any():
                begin(np.flatnonzero(pending), info, state)
            live = ~pending & (case_of >= 0)
            idx = np.flatnonzero(live)
            ti = t[idx]
            md[idx, ti] = info["min_distance"][idx]
            disc[idx, ti] = info["discomfort"][idx]
            pos[idx, ti + 1] = state.robot.position[idx]
            ret[idx] += rewards[idx]
            ended = term | trunc
            danger[idx] += info["danger"][idx] & ~ended[idx]
            t[idx] += 1
            for i in np.flatnonzero(live & ended):
                n = int(t[i])
                res = episode_result(
                    int(case_of[i]),
                    str(info["outcome"][i]),
                    dt=dt,
                    positions=pos[i, : n + 1],
                    min_distances=md[i, :n],
                    discomfort=disc[i, :n],
                    time=float(info["time"][i]),
                )
                done_results[res.case] = (
                    res,
                    {"danger_steps": int(danger[i]), "return": float(ret[i])},
                )
                case_of[i] = -1
                if bar is not None:
                    bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        venv.close()
    ordered = [done_results[c] for c in cases]
    settings = {
        "preset": preset,
        "policy": policy_name,
        "humans": humans,
        "episodes": episodes,
        "first_case": first_case,
        "seed": seed,
        "num_envs": b,
        "time_step": dt,
        "time_limit": cfg.effective_time_limit,
        "config": _jsonable(dataclasses.asdict(cfg)),
    }
    return EvalReport(settings, [r for r, _ in ordered], [e for _, e in ordered])


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}
