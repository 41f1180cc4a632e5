"""The ground-truth social score of a step, computed only from what a rater sees.

A synthetic rater (:mod:`trainer.preference.raters`) judges two segments by their summed
score. The score reads the rater view of each step (:meth:`envsim.record.StepRecord.rater_view`,
:class:`envsim.record.RaterStep`: positions, radii, headings, field of view, goal, and the
collision / discomfort / arrival moments) and nothing the trainer computes (no env reward,
no ``min_distance``, no velocity or action: motion is read off consecutive positions, as a
person watching the replay reads it).

Per step t of a segment (frames t = 0 .. T-1 at times t_t, robot position p_t, goal g)::

    score_t =  w_progress  * (|p_{t-1} - g| - |p_t - g|)          (t >= 1; 0 at t = 0)
             + w_goal      * [the robot reaches its goal at step t]
             - w_collision * [the robot touches a human at step t]
             - w_intrusion * max_h clip((margin - d_h,t) / margin, 0, 1)
             - w_abrupt    * max(0, |v_t - v_{t-1}| - free_dv)     (t >= 2; 0 before)
             - w_time

with d_h,t the surface-to-surface distance |p_t - q_h,t| - r_robot - r_h to human h (every
human drawn in the replay, inside the field of view or not), v_t = (p_t - p_{t-1}) / (t_t -
t_{t-1}) the robot's apparent velocity, so |v_t - v_{t-1}| grows with both abrupt stops
(a speed change) and abrupt turns (a direction change at speed), and ``free_dv`` the change
per step that still reads as smooth. Defaults (:class:`ScoreWeights`), in score units:

    w_progress  1.0 per m of progress towards the goal (ORCA at 1 m/s: ~0.25 per step)
    w_goal      2.0 for arriving
    w_collision 10.0 per collision (an episode ends at its collision)
    w_intrusion 1.0 at full intrusion (touching) into the margin of 0.3 m (the paper's)
    w_abrupt    0.25 per m/s of velocity change beyond free_dv = 0.25 m/s per step
                (1 m/s^2 at 0.25 s per step)
    w_time      0.01 per step

The time term is the same for every 35-step segment (it only matters between segments of
different lengths); it is there so that a full episode's score prefers arriving sooner.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np

from envsim.record import DEFAULT_FOV, RaterStep
from server.store.segment import Segment

__all__ = ["ScoreWeights", "step_scores", "segment_scores", "TERMS"]

#: The score's terms, in the order :func:`step_scores` with ``terms=True`` returns them.
TERMS = ("progress", "goal", "collision", "intrusion", "abrupt", "time")


@dataclass(frozen=True)
class ScoreWeights:
    """Weights and thresholds of the social score (module docstring)."""

    progress: float = 1.0
    goal: float = 2.0
    collision: float = 10.0
    intrusion: float = 1.0
    margin: float = 0.3
    abrupt: float = 0.25
    free_dv: float = 0.25
    time: float = 0.01

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"ScoreWeights.{name} must be finite and >= 0, got {value!r}")
        if self.margin <= 0:
            raise ValueError(f"ScoreWeights.margin must be > 0, got {self.margin}")


def step_scores(
    steps: Sequence[RaterStep], weights: ScoreWeights | None = None, *, terms: bool = False
) -> np.ndarray:
    """The score of every step of a segment seen as ``steps``: (T,) float64, or with
    ``terms`` the signed contribution of each term, (T, len(TERMS))."""
    w = weights if weights is not None else ScoreWeights()
    if len(steps) == 0:
        raise ValueError("a segment needs at least one step")
    for k, s in enumerate(steps):
        if not isinstance(s, RaterStep):
            raise ValueError(f"steps[{k}] must be a RaterStep, got {type(s).__name__}")
    n = len(steps)
    p = np.array([s.robot_position for s in steps], dtype=np.float64)
    g = np.array([s.goal for s in steps], dtype=np.float64)
    t = np.array([s.t for s in steps], dtype=np.float64)
    out = np.zeros((n, len(TERMS)))
    dist = np.hypot(*(p - g).T)
    out[1:, 0] = w.progress * (dist[:-1] - dist[1:])
    out[:, 1] = w.goal * np.array([s.reached_goal for s in steps], dtype=np.float64)
    out[:, 2] = -w.collision * np.array([s.collision for s in steps], dtype=np.float64)
    for k, s in enumerate(steps):
        if not s.human_position:
            continue
        q = np.asarray(s.human_position, dtype=np.float64)
        d = np.hypot(*(q - p[k]).T) - s.robot_radius - np.asarray(s.human_radius)
        out[k, 3] = -w.intrusion * float(np.clip((w.margin - d.min()) / w.margin, 0.0, 1.0))
    if n >= 3:
        v = (p[1:] - p[:-1]) / (t[1:] - t[:-1])[:, None]
        dv = np.hypot(*(v[1:] - v[:-1]).T)
        out[2:, 4] = -w.abrupt * np.maximum(0.0, dv - w.free_dv)
    out[:, 5] = -w.time
    return out if terms else out.sum(axis=1)


def segment_scores(
    segment: Segment,
    weights: ScoreWeights | None = None,
    *,
    fov: float = DEFAULT_FOV,
    terms: bool = False,
) -> np.ndarray:
    """:func:`step_scores` of ``segment``'s records seen through their rater view."""
    return step_scores([r.rater_view(fov) for r in segment.records], weights, terms=terms)
