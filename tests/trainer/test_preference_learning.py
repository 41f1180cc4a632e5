"""Learning the reward from synthetic preferences on the 5-human preset.

A deterministic synthetic rater labels pairs of 35-step segments rolled out by the mixed
behaviours (:func:`trainer.preference.segments.rollout_segments`); a 3-member ensemble
(3 x 64 hidden units: ``bench/feedback.py``'s small budget; the paper's 3 x 256 is
``fapl train``'s default) reading ``fapl train``'s default inputs
(``TrainConfig.reward_inputs``: the observation and the step's events; linear output,
inputs standardised at the first fit: the defaults) is fitted in rounds. On unseen segments the learnt return must rank them like the ground-truth score.

- the fast variant (default suite): 200 labels, 2 uniform rounds, 2 seeds;
- the slow one (``-m slow``): the issue's targets over 3 seeds, the benchmark's pool:
  Spearman >= 0.8 after 300 labels with disagreement selection, disagreement >= uniform at
  300 and 500 labels (mean over seeds), collision AUC >= 0.8 at 500 labels.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trainer.config import TrainConfig
from trainer.preference.curve import CurvePoint, reward_learning_curve
from trainer.preference.learn import FitConfig, segment_returns
from trainer.preference.metrics import spearman
from trainer.preference.raters import SyntheticRater
from trainer.preference.score import segment_scores
from trainer.preference.segments import rollout_segments
from trainer.preference.synthetic import SyntheticSource
from trainer.reward_model import RewardEnsemble

INPUTS = TrainConfig.reward_inputs  # what the model reads of a step: the default


@pytest.fixture
def one_thread():
    # the fits are small: one thread is as fast and does not fight other jobs for the cores
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _sets(seed: int, pool_n: int, test_n: int) -> dict:
    return {
        "pool": rollout_segments(pool_n, np.random.default_rng([seed, 1]), run="pool"),
        "test": rollout_segments(test_n, np.random.default_rng([seed, 2]), run="test"),
    }


def _curve(
    seed: int, sets: dict, method: str, milestones: list[int], **kw
) -> tuple[list[CurvePoint], dict]:
    pool, test = sets["pool"], sets["test"]
    scores = {s.segment_id: segment_scores(s) for s in pool.segments}
    truth = np.array([segment_scores(s).sum() for s in test.segments])
    source = SyntheticSource(scores, [SyntheticRater("oracle")], np.random.default_rng([seed, 3]))
    points = reward_learning_curve(
        pool.features(inputs=INPUTS),
        [s.segment_id for s in pool.segments],
        test.features(inputs=INPUTS),
        truth,
        test.collided,
        source,
        method=method,
        milestones=milestones,
        rng=np.random.default_rng([seed, 4]),
        hidden=64,
        output="linear",
        model_seed=seed,
        **kw,
    )
    return points, {"test": test, "truth": truth}


#: The fast variant's bar (measured with the default inputs 0.852 and 0.847: docs/preference.md).
FAST_SPEARMAN = 0.75


@pytest.mark.parametrize("seed", [0, 1])
def test_learnt_return_ranks_unseen_segments_like_the_ground_truth(seed, one_thread):
    (point,), sets = _curve(
        seed,
        _sets(seed, 30, 20),
        "uniform",
        [200],
        per_round=100,
        fit_config=FitConfig(max_epochs=30, min_epochs=5, patience=10),
    )
    test, truth = sets["test"], sets["truth"]
    env_reward = spearman(np.array([s.meta.stats.ret for s in test.segments]), truth)
    feats = test.features(inputs=INPUTS)
    untrained = spearman(
        segment_returns(
            RewardEnsemble(feats.shape[-1] - 2, 2, hidden=64, output="linear", seed=seed), feats
        ),
        truth,
    )
    print(
        f"seed {seed}: learnt {point.spearman:.3f} (collision AUC {point.collision_auc:.3f}),"
        f" env reward {env_reward:.3f}, untrained {untrained:.3f}"
    )
    assert point.labels == 200
    assert point.spearman >= FAST_SPEARMAN
    assert point.spearman >= untrained + 0.2  # random weights on these inputs rank some
    assert point.fit["best_epoch"] >= 5  # early stopping kept trained weights


@pytest.mark.slow
def test_reward_learning_reaches_the_issue_targets_over_three_seeds(one_thread):
    fit = FitConfig(max_epochs=40, min_epochs=5, patience=10)
    got: dict[str, list[list[CurvePoint]]] = {"disagreement": [], "uniform": []}
    for seed in (0, 1, 2):
        sets = _sets(seed, 120, 60)  # both methods label the same pool
        for method in got:
            points, _ = _curve(seed, sets, method, [300, 500], per_round=50, fit_config=fit)
            got[method].append(points)
    rho = {m: np.array([[p.spearman for p in pts] for pts in r]) for m, r in got.items()}
    auc = np.array([[p.collision_auc for p in pts] for pts in got["disagreement"]])
    print({m: r.round(3).tolist() for m, r in rho.items()}, auc.round(3).tolist())
    assert (rho["disagreement"][:, 0] >= 0.8).all()  # every seed, 300 labels
    assert (rho["disagreement"].mean(0) >= rho["uniform"].mean(0)).all()  # 300 and 500
    assert auc[:, 1].mean() >= 0.8  # 500 labels
    # measured with the default inputs (means over seeds): docs/preference.md, "Tests"
