"""Which pairs to ask about: uniform, ensemble disagreement, entropy.

All three draw a candidate pool of ``n * oversample`` pairs of distinct segments uniformly
(PEBBLE's ``large_batch``; the caller's generator) and keep ``n`` of them:

- ``uniform``: the first ``n`` candidates (oversampling changes nothing but the draws);
- ``disagreement`` (FAPL's default, PEBBLE's "disagreement sampling"): the ``n`` with the
  largest standard deviation across ensemble members of P_m(A > B) = sigmoid(R_m(A) -
  R_m(B)) (population std, ddof 0);
- ``entropy``: the ``n`` whose ensemble-mean P(A > B) is closest to 0.5 (largest binary
  entropy).

Ties in the criterion keep the candidate drawn first (a stable sort), so the selection is
deterministic given the generator. Returns (n, 2) int64 row indices into the segment set;
a pair is never a segment with itself, but the same pair may be drawn twice when the pool
is small (callers that must avoid repeats filter them).
"""

from __future__ import annotations

import numpy as np

__all__ = ["METHODS", "candidate_pairs", "select_pairs", "pair_probabilities"]

METHODS = ("uniform", "disagreement", "entropy")


def candidate_pairs(n_segments: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` uniformly drawn pairs (a, b) of distinct rows in ``0..n_segments-1``, (n, 2)."""
    if n_segments < 2:
        raise ValueError(f"need at least 2 segments to pair, got {n_segments}")
    a = rng.integers(0, n_segments, size=n)
    b = rng.integers(0, n_segments - 1, size=n)
    b = b + (b >= a)  # uniform over the others
    return np.stack([a, b], axis=1).astype(np.int64)


def pair_probabilities(member_returns: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """P_m(A > B) for every member and pair: (M, n), from returns (M, S)."""
    r = np.asarray(member_returns, dtype=np.float64)
    d = r[:, pairs[:, 0]] - r[:, pairs[:, 1]]
    return 0.5 * (1.0 + np.tanh(0.5 * d))  # = sigmoid(d), without overflow


def select_pairs(
    method: str,
    n: int,
    rng: np.random.Generator,
    *,
    n_segments: int,
    member_returns: np.ndarray | None = None,
    oversample: int = 10,
) -> np.ndarray:
    """``n`` pairs chosen by ``method`` (module docstring). ``member_returns`` (M, S): each
    member's predicted return of every segment, needed by disagreement and entropy."""
    if method not in METHODS:
        raise ValueError(f"unknown selection method {method!r}; known: {list(METHODS)}")
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    if isinstance(oversample, bool) or not isinstance(oversample, int) or oversample < 1:
        raise ValueError(f"oversample must be a positive int, got {oversample!r}")
    cands = candidate_pairs(n_segments, n * oversample, rng)
    if method == "uniform":
        return cands[:n]
    if member_returns is None:
        raise ValueError(f"{method} selection needs the members' returns")
    r = np.asarray(member_returns)
    if r.ndim != 2 or r.shape[1] != n_segments:
        raise ValueError(f"member_returns must be (M, {n_segments}), got {r.shape}")
    p = pair_probabilities(r, cands)
    if method == "disagreement":
        crit = p.std(axis=0)
    else:
        crit = -np.abs(p.mean(axis=0) - 0.5)
    keep = np.argsort(-crit, kind="stable")[:n]
    return cands[keep]
