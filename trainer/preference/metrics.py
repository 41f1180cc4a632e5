"""How good a learnt reward is, judged against the ground-truth score.

- :func:`spearman`: rank correlation of two score lists (average ranks for ties; NaN when
  either side is constant);
- :func:`collision_auc`: the probability that a segment without a collision gets a higher
  learnt return than one with (ties count half; the Mann-Whitney AUC): 1 = every collision
  segment ranked below every clean one, 0.5 = chance;
- :func:`label_accuracy`: how often the sign of R(A) - R(B) agrees with non-tie labels.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["spearman", "collision_auc", "label_accuracy"]


def rankdata(a: np.ndarray) -> np.ndarray:
    """scipy.stats.rankdata (average ranks for ties), imported when first needed: scipy.stats
    takes seconds to import, and every preference-learning process imports this module."""
    from scipy.stats import rankdata as ranks

    return ranks(a)


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(f"x and y must be 1-d of one length, got {x.shape}, {y.shape}")
    rx, ry = rankdata(x), rankdata(y)
    if rx.std() == 0 or ry.std() == 0:
        return math.nan
    return float(np.corrcoef(rx, ry)[0, 1])


def collision_auc(returns: np.ndarray, collided: np.ndarray) -> float:
    r = np.asarray(returns, dtype=np.float64)
    c = np.asarray(collided, dtype=bool)
    n_pos, n_neg = int((~c).sum()), int(c.sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    ranks = rankdata(r)
    return float((ranks[~c].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def label_accuracy(returns: np.ndarray, pairs: np.ndarray, preferences: np.ndarray) -> float:
    r = np.asarray(returns, dtype=np.float64)
    p = np.asarray(preferences, dtype=np.float64)
    decided = p != 0.5
    if not decided.any():
        return math.nan
    d = r[pairs[decided, 0]] - r[pairs[decided, 1]]
    return float(((d > 0) == (p[decided] > 0.5)).mean())
