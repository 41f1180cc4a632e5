"""Synthetic raters: B-Pref's simulated teacher on the ground-truth social score.

A :class:`SyntheticRater` judges a pair of segments A, B from their per-step scores
(:mod:`trainer.preference.score`, computed from the rater view only) the way B-Pref's
``SimTeacher`` does (Lee et al., "B-Pref: Benchmarking Preference-Based Reinforcement
Learning", 2021), with its five knobs (:class:`RaterKnobs`):

1. **skip** (``skip_threshold``): if neither segment's return (undiscounted sum of scores)
   exceeds the threshold the rater skips the pair (both are uninformative): no label
   (``None``). Default ``-inf``: never skips.
2. **myopia** (``gamma``): the returns compared are discounted towards the *end* of the
   segment, ``R = sum_t gamma^(T-1-t) score_t`` (the rater remembers the last seconds best);
   1 = not myopic.
3. **rationality** (``beta``): ``P(A > B) = sigmoid(beta * (R_A - R_B))``, the label drawn
   from it; ``beta = inf`` is the deterministic rater (1 if R_A > R_B, 0 if R_A < R_B,
   0.5 if equal).
4. **mistake** (``mistake``): with this probability the label is flipped (1 <-> 0).
5. **tie** (``tie_threshold``): if the undiscounted returns differ by less than the
   threshold the label is 0.5 whatever steps 3-4 gave ("equally preferable").

Labels follow the project's convention ``preference = P(A > B)``: 1.0 for (1, 0), 0.0 for
(0, 1), 0.5 for (0.5, 0.5). Randomness comes from the ``numpy.random.Generator`` passed to
:meth:`SyntheticRater.label`; every call draws exactly two uniforms whatever the knobs and
the outcome, so the stream of later labels does not depend on earlier pairs' contents.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

__all__ = ["RaterKnobs", "SyntheticRater"]


@dataclass(frozen=True)
class RaterKnobs:
    """B-Pref's teacher parameters (module docstring)."""

    beta: float = math.inf
    gamma: float = 1.0
    mistake: float = 0.0
    tie_threshold: float = 0.0
    skip_threshold: float = -math.inf

    def __post_init__(self) -> None:
        if not (self.beta > 0):
            raise ValueError(f"beta must be > 0 (inf: deterministic), got {self.beta!r}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma!r}")
        if not 0 <= self.mistake <= 1:
            raise ValueError(f"mistake must be in [0, 1], got {self.mistake!r}")
        if not self.tie_threshold >= 0:
            raise ValueError(f"tie_threshold must be >= 0, got {self.tie_threshold!r}")
        if math.isnan(self.skip_threshold):
            raise ValueError("skip_threshold must not be NaN")

    def to_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass(frozen=True)
class SyntheticRater:
    """One simulated rater: a name (its identity in judgements) and its knobs."""

    name: str
    knobs: RaterKnobs = RaterKnobs()

    def returns(self, scores: np.ndarray) -> tuple[float, float]:
        """(undiscounted, myopically discounted) return of a segment's per-step scores."""
        s = np.asarray(scores, dtype=np.float64)
        if s.ndim != 1 or s.size == 0:
            raise ValueError(f"scores must be a non-empty 1-d array, got shape {s.shape}")
        weights = self.knobs.gamma ** np.arange(s.size - 1, -1, -1, dtype=np.float64)
        return math.fsum(s), math.fsum(weights * s)

    def label(
        self, scores_a: np.ndarray, scores_b: np.ndarray, rng: np.random.Generator
    ) -> float | None:
        """P(A > B) as this rater answers it: 1.0, 0.5 or 0.0, or None when it skips."""
        k = self.knobs
        u_choice, u_mistake = rng.random(2)
        sum_a, disc_a = self.returns(scores_a)
        sum_b, disc_b = self.returns(scores_b)
        if max(sum_a, sum_b) < k.skip_threshold:
            return None
        diff = disc_a - disc_b
        if math.isinf(k.beta):
            pref = 1.0 if diff > 0 else 0.0 if diff < 0 else 0.5
        else:
            z = k.beta * diff
            p = 1.0 / (1.0 + math.exp(-z)) if z >= 0 else math.exp(z) / (1.0 + math.exp(z))
            pref = 1.0 if u_choice < p else 0.0
        if pref != 0.5 and u_mistake < k.mistake:
            pref = 1.0 - pref
        if abs(sum_a - sum_b) < k.tie_threshold:
            pref = 0.5
        return pref
