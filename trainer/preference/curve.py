"""Reward-model quality against labels: active reward learning on a fixed pool of segments.

:func:`reward_learning_curve` is Algorithm 2 (active reward learning) without the policy:
rounds of ``per_round`` queries chosen from a pool of segments by a selection method (the
first round always uniform: the untrained ensemble's disagreement means nothing), judged by a
:class:`~trainer.preference.source.JudgementSource` (synthetic raters here), aggregated per
pair, then a warm-started refit of the ensemble on every label so far. At each label
milestone the learnt return of unseen test segments is compared with their ground-truth
score (:mod:`trainer.preference.metrics`). The same function backs the learning tests and
``bench/feedback.py``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from trainer.preference.aggregate import aggregate
from trainer.preference.learn import FitConfig, RewardLearner, segment_returns
from trainer.preference.metrics import collision_auc, label_accuracy, spearman
from trainer.preference.selection import select_pairs
from trainer.preference.source import JudgementSource, Pair
from trainer.reward_model import RewardEnsemble

__all__ = ["CurvePoint", "reward_learning_curve"]


@dataclass(frozen=True)
class CurvePoint:
    """Quality at one label milestone. ``labels``: labelled pairs used to fit;
    ``spearman`` / ``collision_auc``: learnt vs ground-truth return on the test segments;
    ``test_accuracy``: of the ground-truth order on ``test_pairs`` random test pairs;
    ``fit``: the last fit's :class:`~trainer.preference.learn.FitReport` as a dict."""

    labels: int
    spearman: float
    collision_auc: float
    test_accuracy: float
    fit: dict[str, Any] = field(default_factory=dict)


def reward_learning_curve(
    pool_features: np.ndarray,
    pool_ids: Sequence[str],
    test_features: np.ndarray,
    test_scores: np.ndarray,
    test_collided: np.ndarray,
    source: JudgementSource,
    *,
    method: str,
    milestones: Sequence[int],
    rng: np.random.Generator,
    per_round: int = 50,
    oversample: int = 10,
    members: int = 3,
    hidden: int = 256,
    output: str = "tanh",
    model_seed: int = 0,
    fit_config: FitConfig | None = None,
    test_pairs: int = 2000,
) -> list[CurvePoint]:
    """Labels up to ``max(milestones)`` in rounds; a :class:`CurvePoint` per milestone.

    ``pool_features`` (S, L, D + A): the reward model's inputs of the pool's segments, whose
    ids ``pool_ids`` the ``source`` knows; ``test_*``: unseen segments' inputs, per-segment
    ground-truth returns (S_test,) and collision flags. Queries are never repeated.
    """
    miles = sorted({int(m) for m in milestones})
    if not miles or miles[0] < 1:
        raise ValueError(f"milestones must be positive label counts, got {milestones!r}")
    s = len(pool_ids)
    d = pool_features.shape[-1] - 2
    model = RewardEnsemble(d, 2, members=members, hidden=hidden, output=output, seed=model_seed)
    learner = RewardLearner(model, fit_config)
    tp = np.stack([rng.permutation(len(test_scores))[:2] for _ in range(test_pairs)])
    gt = test_scores[tp[:, 0]] - test_scores[tp[:, 1]]
    tp, gt_pref = tp[gt != 0], (gt[gt != 0] > 0).astype(np.float64)
    asked: set[tuple[int, int]] = set()
    pairs_so_far: list[tuple[int, int]] = []
    labels: dict[str, float] = {}
    key_of: dict[str, tuple[int, int]] = {}
    judgements = []
    out: list[CurvePoint] = []
    rounds = 0
    report = None
    while len(labels) < miles[-1]:
        want = min(per_round, next(m for m in miles if m > len(labels)) - len(labels))
        chosen_method = method if rounds > 0 else "uniform"
        returns = segment_returns(model, pool_features, reduce="none") if rounds > 0 else None
        new: list[Pair] = []
        tries = 0
        while len(new) < want:
            tries += 1
            if tries > 100:
                raise RuntimeError("could not find new pairs to query; the pool is too small")
            cand = select_pairs(
                chosen_method,
                want - len(new),
                rng,
                n_segments=s,
                member_returns=returns,
                oversample=oversample,
            )
            for a, b in cand.tolist():
                if (a, b) in asked or (b, a) in asked:
                    continue
                asked.add((a, b))
                key = f"q{len(asked)}"
                key_of[key] = (a, b)
                new.append(Pair(key, pool_ids[a], pool_ids[b]))
        source.request(new)
        judgements.extend(source.poll())
        agg = aggregate(judgements)
        for p in new:
            if p.key in agg:
                labels[p.key] = agg[p.key]
                pairs_so_far.append(key_of[p.key])
        rounds += 1
        report = learner.fit(
            pool_features,
            np.asarray(pairs_so_far, dtype=np.int64),
            np.asarray([labels[k] for k in labels], dtype=np.float64),
            rng,
        )
        if len(labels) in miles:
            r = segment_returns(model, test_features)
            out.append(
                CurvePoint(
                    labels=len(labels),
                    spearman=spearman(r, test_scores),
                    collision_auc=collision_auc(r, test_collided),
                    test_accuracy=label_accuracy(r, tp, gt_pref),
                    fit=report.to_dict(),
                )
            )
    return out
