"""Navigation metrics: per-episode results and their aggregate over a test set.

Everything here is a pure function of per-episode quantities; nothing touches an env.

Definitions (lengths in m, times in s):

- **outcome** of an episode: ``"success"`` (robot reached its goal), ``"collision"`` (robot
  touched a human) or ``"timeout"`` (time limit reached first).
- **success / collision / time-out rate**: the fraction of episodes with that outcome; the
  three sum to 1.
- **mean time to goal**: mean of ``time`` over *successful* episodes only (CrowdNav's and the
  paper's convention); ``None`` when no episode succeeded.
- **discomfort frequency** (the paper's "percentage of duration where the robot is too close
  to a human", margin 0.3 m surface to surface) is pooled over steps, as CrowdNav's
  explorer pools its danger frequency::

      discomfort_frequency = sum_e discomfort_steps_e / sum_e steps_e

  over *all* episodes whatever their outcome; a time-out counts its full length, a
  collision its steps up to and including the colliding one. A step is a discomfort step
  when the closest surface-to-surface robot-human distance during the step is < 0.3 m
  (the env's ``info["discomfort"]``). The per-episode mean
  ``mean_e(discomfort_steps_e / steps_e)`` is reported beside it as
  ``discomfort_frequency_episode_mean``; it weighs short episodes as much as long ones.
- **minimum separation** of an episode: the smallest per-step ``min_distance`` (surface to
  surface, negative when overlapping, ``inf`` with no humans). Aggregated as the mean over
  episodes with a finite value and as the overall minimum.
- **path length**: ``sum_t |p_{t+1} - p_t|`` over the robot's positions ``p_0 .. p_T``
  (the start and the position after each of the ``T`` steps).
- **jerk**: mean norm of the third finite difference of the robot's positions,
  ``j_t = (p_{t+3} - 3 p_{t+2} + 3 p_{t+1} - p_t) / dt^3`` for ``t = 0 .. T-3``, i.e.
  ``mean_t |j_t|`` in m/s^3. With a velocity-controlled robot, ``(p_{t+1} - p_t) / dt`` is
  the velocity it executed during step t, so this is the mean change of acceleration per
  step. Undefined (``nan`` here, ``null`` in JSON) for episodes of fewer than 3 steps.

Uncertainty (:func:`bootstrap_intervals`): a percentile bootstrap over episodes -- resample
the test set's episodes with replacement (2000 times, a fixed generator, so the intervals
are reproducible), recompute each aggregate above on every resample (the pooled discomfort
frequency as a ratio of resampled sums), and report the 2.5th and 97.5th percentiles.

Time and path length are averaged over successful episodes only (an episode cut short by a
collision is not a shorter route); jerk over all episodes where it is defined.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

__all__ = [
    "DISCOMFORT_DISTANCE",
    "OUTCOMES",
    "EpisodeResult",
    "episode_result",
    "path_length",
    "jerk",
    "rates",
    "mean_success_time",
    "discomfort_frequency",
    "summarize",
    "bootstrap_intervals",
]

#: The paper's discomfort margin (m, surface to surface), after Rios-Martinez et al. 2015.
DISCOMFORT_DISTANCE = 0.3
#: The possible episode outcomes, in the order reports list them.
OUTCOMES = ("success", "collision", "timeout")


def _positions(name: str, positions: Any) -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"{name} must have shape (T+1, 2), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{name} must be finite, got non-finite values")
    return p


def path_length(positions: Any) -> float:
    """Length (m) of the polyline through ``positions`` (shape (T+1, 2), m); 0 for T = 0."""
    p = _positions("positions", positions)
    if len(p) < 2:
        return 0.0
    return float(np.sum(np.hypot(*np.diff(p, axis=0).T)))


def jerk(positions: Any, dt: float) -> float:
    """Mean jerk norm (m/s^3) of positions sampled every ``dt`` s; see the module docstring.

    ``positions`` has shape (T+1, 2) in m. Returns ``nan`` when T < 3 (no third difference).
    """
    p = _positions("positions", positions)
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt}")
    if len(p) < 4:
        return math.nan
    third = np.diff(p, n=3, axis=0) / dt**3
    return float(np.mean(np.hypot(*third.T)))


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an int, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


@dataclass(frozen=True)
class EpisodeResult:
    """What one test episode produced; see the module docstring for each definition.

    ``case``: test-case index; ``outcome``: one of :data:`OUTCOMES`; ``time``: simulated
    duration (s); ``steps``: steps taken (>= 1); ``discomfort_steps``: steps with a human
    closer than 0.3 m (0 .. steps); ``min_separation``: smallest surface distance (m, may be
    negative, ``inf`` with no humans); ``path_length`` (m, >= 0); ``jerk`` (m/s^3, >= 0, or
    ``nan`` when undefined).
    """

    case: int
    outcome: str
    time: float
    steps: int
    discomfort_steps: int
    min_separation: float
    path_length: float
    jerk: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "case", _check_int("case", self.case, 0))
        if self.outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {OUTCOMES}, got {self.outcome!r}")
        object.__setattr__(self, "steps", _check_int("steps", self.steps, 1))
        ds = _check_int("discomfort_steps", self.discomfort_steps, 0)
        if ds > self.steps:
            raise ValueError(f"discomfort_steps ({ds}) must be <= steps ({self.steps})")
        object.__setattr__(self, "discomfort_steps", ds)
        for name in ("time", "min_separation", "path_length", "jerk"):
            try:
                object.__setattr__(self, name, float(getattr(self, name)))
            except (TypeError, ValueError):
                raise ValueError(f"{name} must be a number, got {getattr(self, name)!r}") from None
        if not (math.isfinite(self.time) and self.time >= 0):
            raise ValueError(f"time must be a finite number of seconds >= 0, got {self.time}")
        if math.isnan(self.min_separation) or self.min_separation == -math.inf:
            raise ValueError(f"min_separation must be a number or +inf, got {self.min_separation}")
        if not (math.isfinite(self.path_length) and self.path_length >= 0):
            raise ValueError(f"path_length must be finite and >= 0, got {self.path_length}")
        if not (math.isnan(self.jerk) or (math.isfinite(self.jerk) and self.jerk >= 0)):
            raise ValueError(f"jerk must be finite and >= 0 (or nan if undefined), got {self.jerk}")

    @property
    def discomfort_frequency(self) -> float:
        """This episode's fraction of discomfort steps."""
        return self.discomfort_steps / self.steps

    def to_json(self) -> dict[str, Any]:
        """Plain JSON types; ``inf``/``nan`` (no human / undefined jerk) become ``null``."""
        d = asdict(self)
        for k in ("min_separation", "jerk"):
            if not math.isfinite(d[k]):
                d[k] = None
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> EpisodeResult:
        """Inverse of :meth:`to_json`."""
        try:
            return cls(
                case=d["case"],
                outcome=d["outcome"],
                time=d["time"],
                steps=d["steps"],
                discomfort_steps=d["discomfort_steps"],
                min_separation=math.inf if d["min_separation"] is None else d["min_separation"],
                path_length=d["path_length"],
                jerk=math.nan if d["jerk"] is None else d["jerk"],
            )
        except KeyError as exc:
            raise ValueError(f"episode result is missing field {exc.args[0]!r}") from None


def episode_result(
    case: int,
    outcome: str,
    *,
    dt: float,
    positions: Any,
    min_distances: Any,
    discomfort: Any | None = None,
    time: float | None = None,
) -> EpisodeResult:
    """Build an :class:`EpisodeResult` from one episode's per-step data.

    ``positions``: robot positions (T+1, 2) in m, the start then one row after each step;
    ``min_distances``: (T,) closest surface-to-surface robot-human distance of each step (m);
    ``discomfort``: (T,) bools, default ``min_distances < DISCOMFORT_DISTANCE``; ``time``: the
    episode's duration in s, default ``T * dt``.
    """
    p = _positions("positions", positions)
    md = np.asarray(min_distances, dtype=np.float64)
    steps = len(p) - 1
    if md.shape != (steps,):
        raise ValueError(
            f"min_distances must have shape ({steps},) (one per step of positions), got {md.shape}"
        )
    if np.any(np.isnan(md)):
        raise ValueError("min_distances must not contain NaN")
    if discomfort is None:
        disc = md < DISCOMFORT_DISTANCE
    else:
        disc = np.asarray(discomfort, dtype=bool)
        if disc.shape != (steps,):
            raise ValueError(f"discomfort must have shape ({steps},), got {disc.shape}")
    return EpisodeResult(
        case=case,
        outcome=outcome,
        time=steps * float(dt) if time is None else time,
        steps=steps,
        discomfort_steps=int(np.count_nonzero(disc)),
        min_separation=float(md.min()) if steps else math.inf,
        path_length=path_length(p),
        jerk=jerk(p, dt),
    )


def _results(results: Iterable[EpisodeResult]) -> list[EpisodeResult]:
    out = list(results)
    if not out:
        raise ValueError("results must hold at least one EpisodeResult, got none")
    for i, r in enumerate(out):
        if not isinstance(r, EpisodeResult):
            raise ValueError(f"results[{i}] must be an EpisodeResult, got {type(r).__name__}")
    return out


def rates(results: Iterable[EpisodeResult]) -> dict[str, float]:
    """``{"success_rate", "collision_rate", "timeout_rate"}``: fractions that sum to 1."""
    rs = _results(results)
    n = len(rs)
    return {f"{o}_rate": sum(r.outcome == o for r in rs) / n for o in OUTCOMES}


def mean_success_time(results: Iterable[EpisodeResult]) -> float | None:
    """Mean ``time`` (s) over successful episodes; ``None`` if none succeeded."""
    times = [r.time for r in _results(results) if r.outcome == "success"]
    return math.fsum(times) / len(times) if times else None


def discomfort_frequency(results: Iterable[EpisodeResult]) -> float:
    """Pooled discomfort frequency: sum of discomfort steps / sum of steps, all episodes."""
    rs = _results(results)
    return sum(r.discomfort_steps for r in rs) / sum(r.steps for r in rs)


def _mean(values: Sequence[float]) -> float | None:
    return math.fsum(values) / len(values) if values else None


def summarize(results: Iterable[EpisodeResult]) -> dict[str, Any]:
    """Aggregate metrics of a test set, as a JSON-ready dict (``None`` where undefined).

    Keys: ``episodes``, ``success_rate``, ``collision_rate``, ``timeout_rate``,
    ``mean_success_time`` (s), ``discomfort_frequency`` (pooled, see module docstring),
    ``discomfort_frequency_episode_mean``, ``total_steps``, ``discomfort_steps``,
    ``min_separation_mean`` / ``min_separation_min`` (m), ``path_length_mean`` (m, successes),
    ``jerk_mean`` (m/s^3, episodes with >= 3 steps).
    """
    rs = _results(results)
    successes = [r for r in rs if r.outcome == "success"]
    seps = [r.min_separation for r in rs if math.isfinite(r.min_separation)]
    jerks = [r.jerk for r in rs if not math.isnan(r.jerk)]
    return {
        "episodes": len(rs),
        **rates(rs),
        "mean_success_time": mean_success_time(rs),
        "discomfort_frequency": discomfort_frequency(rs),
        "discomfort_frequency_episode_mean": _mean([r.discomfort_frequency for r in rs]),
        "total_steps": sum(r.steps for r in rs),
        "discomfort_steps": sum(r.discomfort_steps for r in rs),
        "min_separation_mean": _mean(seps),
        "min_separation_min": min(seps) if seps else None,
        "path_length_mean": _mean([r.path_length for r in successes]),
        "jerk_mean": _mean(jerks),
    }


#: the aggregates :func:`bootstrap_intervals` gives intervals for
INTERVAL_METRICS = (
    "success_rate",
    "collision_rate",
    "timeout_rate",
    "mean_success_time",
    "discomfort_frequency",
    "min_separation_mean",
    "path_length_mean",
    "jerk_mean",
)


def bootstrap_intervals(
    results: Iterable[EpisodeResult],
    *,
    level: float = 0.95,
    resamples: int = 2000,
    seed: int = 0,
) -> dict[str, list[float] | None]:
    """Percentile-bootstrap intervals ``[lo, hi]`` of the :data:`INTERVAL_METRICS` (module
    docstring); ``None`` where the aggregate is undefined on every resample. Deterministic:
    the resamples come from ``numpy.random.default_rng(seed)``."""
    rs = _results(results)
    if not 0 < level < 1:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    resamples = _check_int("resamples", resamples, 1)
    n = len(rs)
    idx = np.random.default_rng(seed).integers(0, n, size=(resamples, n))
    outcome = np.array([r.outcome for r in rs])
    succ = (outcome == "success").astype(np.float64)
    time = np.array([r.time for r in rs])
    steps = np.array([r.steps for r in rs], dtype=np.float64)
    disc = np.array([r.discomfort_steps for r in rs], dtype=np.float64)
    sep = np.array([r.min_separation for r in rs])
    path = np.array([r.path_length for r in rs])
    jrk = np.array([r.jerk for r in rs])

    def ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
        top, bottom = num[idx].sum(1), den[idx].sum(1)
        return np.divide(top, bottom, out=np.full(resamples, np.nan), where=bottom > 0)

    sep_ok = np.isfinite(sep).astype(np.float64)
    jerk_ok = (~np.isnan(jrk)).astype(np.float64)
    stats = {
        "success_rate": succ[idx].mean(1),
        "collision_rate": (outcome == "collision").astype(np.float64)[idx].mean(1),
        "timeout_rate": (outcome == "timeout").astype(np.float64)[idx].mean(1),
        "mean_success_time": ratio(time * succ, succ),
        "discomfort_frequency": ratio(disc, steps),
        "min_separation_mean": ratio(np.where(sep_ok > 0, sep, 0.0), sep_ok),
        "path_length_mean": ratio(path * succ, succ),
        "jerk_mean": ratio(np.where(jerk_ok > 0, jrk, 0.0), jerk_ok),
    }
    tail = 100 * (1 - level) / 2
    out: dict[str, list[float] | None] = {}
    for name, values in stats.items():
        ok = values[~np.isnan(values)]
        out[name] = (
            None
            if ok.size == 0
            else [float(np.percentile(ok, tail)), float(np.percentile(ok, 100 - tail))]
        )
    return out
