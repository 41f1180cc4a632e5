"""Several judgements of one pair made into one training label.

:func:`aggregate` is the mean preference P(A > B) of a pair's judgements (skips ignored),
optionally weighted per rater; :func:`gold_reliability` gives such weights from the gold
pairs: a rater's agreement with the known answers, ``agreement = 1 - |preference - gold|``
(1 for the right answer, 0.5 for a tie on a clear pair, 0 for the wrong one), smoothed with a
Beta-like prior of ``prior`` agreements and ``prior`` disagreements (a rater with no gold
judgement gets :data:`NO_GOLD` = 0.5, the weight of a coin). Weights of 0 drop a rater.
:func:`reliability` is the same weight from a rater's gold count and mean absolute
difference, as the labelling service reports them (``GET /gold-agreement``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

from trainer.preference.source import Judgement, Pair

__all__ = ["NO_GOLD", "aggregate", "gold_reliability", "reliability"]

#: The reliability of a rater without a gold judgement: the prior alone, a coin's.
NO_GOLD = 0.5


def reliability(n_gold: int, mean_abs_diff: float, *, prior: float = 1.0) -> float:
    """(agreements + prior) / (n_gold + 2 prior), where agreements = n_gold (1 - mean_abs_diff):
    the weight of a rater with ``n_gold`` gold judgements off the answers by ``mean_abs_diff``
    on average."""
    if not prior > 0:
        raise ValueError(f"prior must be > 0, got {prior!r}")
    if n_gold < 0 or not 0 <= mean_abs_diff <= 1:
        raise ValueError(
            f"need n_gold >= 0 and mean_abs_diff in [0, 1], got {n_gold}, {mean_abs_diff}"
        )
    return (n_gold * (1.0 - mean_abs_diff) + prior) / (n_gold + 2 * prior)


def gold_reliability(
    judgements: Iterable[Judgement], pairs: Mapping[str, Pair], *, prior: float = 1.0
) -> dict[str, float]:
    """rater -> (agreements + prior) / (gold judgements + 2 prior), over gold pairs."""
    if not prior > 0:
        raise ValueError(f"prior must be > 0, got {prior!r}")
    agree: dict[str, float] = {}
    count: dict[str, int] = {}
    for j in judgements:
        agree.setdefault(j.rater, 0.0)
        count.setdefault(j.rater, 0)
        pair = pairs.get(j.pair)
        if pair is None or not pair.is_gold or j.preference is None:
            continue
        agree[j.rater] += 1.0 - abs(j.preference - float(pair.gold_preference))
        count[j.rater] += 1
    return {r: (agree[r] + prior) / (count[r] + 2 * prior) for r in agree}


def aggregate(
    judgements: Iterable[Judgement],
    weights: Mapping[str, float] | None = None,
    *,
    default: float = 1.0,
) -> dict[str, float]:
    """pair key -> (weighted) mean preference of its non-skip judgements, in first-seen order.

    Pairs with only skips (or only zero-weight raters) are left out. ``weights``: rater ->
    weight >= 0 (raters missing from it weigh ``default``; :data:`NO_GOLD` for reliabilities).
    The sums are exactly rounded (``math.fsum``), so a label does not depend on the order its
    judgements arrived in.
    """
    terms: dict[str, list[float]] = {}
    masses: dict[str, list[float]] = {}
    for j in judgements:
        if j.preference is None:
            continue
        w = 1.0 if weights is None else float(weights.get(j.rater, default))
        if w < 0:
            raise ValueError(f"rater {j.rater!r} has a negative weight {w}")
        terms.setdefault(j.pair, []).append(w * j.preference)
        masses.setdefault(j.pair, []).append(w)
    mass = {k: math.fsum(v) for k, v in masses.items()}
    return {k: math.fsum(terms[k]) / mass[k] for k in terms if mass[k] > 0}
