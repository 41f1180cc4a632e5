"""Learning the reward from synthetic preferences on the 5-human preset (fast variant).

A deterministic synthetic rater labels 200 pairs of 35-step segments rolled out by the mixed
behaviours; a 3-member ensemble (3 x 64 hidden units: the fast variant of the paper's
3 x 256, which ``bench/feedback.py --budget full`` measures) is fitted in two rounds. On
unseen segments the learnt return must rank them like the ground-truth score, far better
than the untrained ensemble does. (The env's own Eq. 1 return is printed for comparison: it
ranks these segments better still at 200 labels, ~0.7; see docs/preference.md.)
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trainer.preference.curve import reward_learning_curve
from trainer.preference.learn import FitConfig, segment_returns
from trainer.preference.metrics import spearman
from trainer.preference.raters import SyntheticRater
from trainer.preference.score import segment_scores
from trainer.preference.segments import rollout_segments
from trainer.preference.synthetic import SyntheticSource
from trainer.reward_model import RewardEnsemble


@pytest.fixture
def one_thread():
    # the fits are small: one thread is as fast and does not fight other jobs for the cores
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.parametrize("seed", [0, 1])
def test_learnt_return_ranks_unseen_segments_like_the_ground_truth(seed, one_thread):
    pool = rollout_segments(30, np.random.default_rng([seed, 1]), run="pool")
    test = rollout_segments(20, np.random.default_rng([seed, 2]), run="test")
    scores = {s.segment_id: segment_scores(s) for s in pool.segments}
    truth = np.array([segment_scores(s).sum() for s in test.segments])
    source = SyntheticSource(scores, [SyntheticRater("oracle")], np.random.default_rng([seed, 3]))
    (point,) = reward_learning_curve(
        pool.features(),
        [s.segment_id for s in pool.segments],
        test.features(),
        truth,
        test.collided,
        source,
        method="uniform",
        milestones=[200],
        rng=np.random.default_rng([seed, 4]),
        per_round=100,
        hidden=64,
        model_seed=seed,
        fit_config=FitConfig(max_epochs=30, min_epochs=5, patience=10),
    )
    env_reward = spearman(np.array([s.meta.stats.ret for s in test.segments]), truth)
    untrained = spearman(
        segment_returns(RewardEnsemble(35, 2, hidden=64, seed=seed), test.features()), truth
    )
    print(
        f"seed {seed}: learnt {point.spearman:.3f}, env reward {env_reward:.3f}, untrained {untrained:.3f}"
    )
    assert point.labels == 200
    assert point.spearman >= 0.5
    assert point.spearman >= untrained + 0.3
    assert point.fit["best_epoch"] >= 5  # early stopping kept trained weights
