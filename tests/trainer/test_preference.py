"""trainer.preference: BT loss, selection, raters, the judgement source, aggregation,
segments and scores, relabelling (the learning test is in test_preference_learning.py)."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
import torch

from envsim.env import observation
from envsim.record import RaterStep
from trainer.buffers import ReplayBuffer, Source
from trainer.obs import ObsSpec
from trainer.preference.aggregate import aggregate, gold_reliability
from trainer.preference.learn import (
    FitConfig,
    RewardLearner,
    bt_loss,
    inputs_reward_fn,
    member_returns,
    segment_returns,
)
from trainer.preference.metrics import collision_auc, spearman
from trainer.preference.raters import RaterKnobs, SyntheticRater
from trainer.preference.score import TERMS, ScoreWeights, segment_scores, step_scores
from trainer.preference.segments import (
    EVENT_FEATURES,
    cut_windows,
    event_features,
    rollout_segments,
)
from trainer.preference.selection import candidate_pairs, pair_probabilities, select_pairs
from trainer.preference.source import Judgement, JudgementSource, Pair
from trainer.preference.synthetic import SyntheticSource
from trainer.reward_model import RewardEnsemble


@pytest.fixture(autouse=True)
def one_thread():
    # small models: one thread is as fast, and does not fight other jobs for the cores
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ------------------------------------------------------------------------------ BT loss
def test_bt_loss_matches_a_hand_computed_example_with_a_tie():
    ra = torch.tensor([1.0, 0.0, 2.0])
    rb = torch.tensor([0.0, 0.0, 1.0])
    y = torch.tensor([1.0, 0.5, 0.0])
    # -log sigmoid(1) = log(1 + e^-1); a tie at equal returns = log 2; -log sigmoid(-1)
    expected = (math.log(1 + math.exp(-1)) + math.log(2) + math.log(1 + math.e)) / 3
    assert float(bt_loss(ra, rb, y)) == pytest.approx(expected, abs=1e-6)
    assert expected == pytest.approx(0.7732235, abs=1e-6)
    # a tie pulls unequal returns together: the gradient on R_A - R_B = 2 is positive
    d = torch.tensor([2.0], requires_grad=True)
    bt_loss(d, torch.zeros(1), torch.tensor([0.5])).backward()
    assert float(d.grad) == pytest.approx(1 / (1 + math.exp(-2)) - 0.5, abs=1e-6)


def test_member_returns_sum_each_members_step_rewards():
    model = RewardEnsemble(6, 2, members=3, hidden=16, seed=1)
    x = torch.randn(4, 5, 8, generator=torch.Generator().manual_seed(0))
    got = member_returns(model, x)
    rows = x.reshape(-1, 8)
    per_step = model(rows[:, :6], rows[:, 6:]).reshape(3, 4, 5)
    torch.testing.assert_close(got, per_step.sum(-1))


# ---------------------------------------------------------------------------- selection
def test_disagreement_picks_the_pairs_the_members_disagree_on():
    # segments 0-3: every member agrees; segment 4: members say -3, 0, +3
    r = np.array([[0.0, 1.0, 2.0, 3.0, -3.0], [0.0, 1.0, 2.0, 3.0, 0.0], [0.0, 1.0, 2.0, 3.0, 3.0]])
    picked = select_pairs(
        "disagreement", 3, np.random.default_rng(0), n_segments=5, member_returns=r, oversample=20
    )
    assert all(4 in p for p in picked.tolist())
    # exactly the top-3 std of the same candidate pool, first drawn first among ties
    cands = candidate_pairs(5, 60, np.random.default_rng(0))
    std = pair_probabilities(r, cands).std(axis=0)
    np.testing.assert_array_equal(picked, cands[np.argsort(-std, kind="stable")[:3]])
    # uniform: the first candidates; entropy: mean P closest to 1/2 (equal mean returns)
    np.testing.assert_array_equal(
        select_pairs("uniform", 4, np.random.default_rng(0), n_segments=5),
        candidate_pairs(5, 40, np.random.default_rng(0))[:4],
    )
    ent = select_pairs(
        "entropy", 1, np.random.default_rng(0), n_segments=5, member_returns=r, oversample=20
    )
    assert sorted(ent[0].tolist()) == [0, 4]
    # deterministic given the generator
    again = select_pairs(
        "disagreement", 3, np.random.default_rng(0), n_segments=5, member_returns=r, oversample=20
    )
    np.testing.assert_array_equal(picked, again)
    with pytest.raises(ValueError, match="needs the members"):
        select_pairs("disagreement", 1, np.random.default_rng(0), n_segments=5)


def test_candidate_pairs_are_of_distinct_segments_and_cover_all():
    c = candidate_pairs(4, 4000, np.random.default_rng(3))
    assert (c[:, 0] != c[:, 1]).all()
    counts = np.bincount(c[:, 1], minlength=4)
    assert counts.min() > 900  # uniform over the 4 rows


# ------------------------------------------------------------------------------- raters
def _draws(rater, a, b, n, seed=0):
    rng = np.random.default_rng(seed)
    return [rater.label(a, b, rng) for _ in range(n)]


def test_rater_mistake_rate_within_tolerance():
    rater = SyntheticRater("r", RaterKnobs(mistake=0.2))
    labels = np.array(_draws(rater, np.array([1.0, 1.0]), np.array([0.0, 0.5]), 20000))
    assert set(labels.tolist()) == {0.0, 1.0}
    assert abs((labels == 0.0).mean() - 0.2) < 0.01  # 5 sigma is 0.014
    # no mistakes: always right; exact equality is a tie
    assert set(_draws(SyntheticRater("r"), np.ones(2), np.zeros(2), 50)) == {1.0}
    assert set(_draws(SyntheticRater("r"), np.ones(2), np.ones(2), 5)) == {0.5}


def test_rater_tie_and_skip_rates_within_tolerance():
    rng = np.random.default_rng(1)
    diffs = rng.uniform(-1, 1, 20000)
    tie = SyntheticRater("t", RaterKnobs(tie_threshold=0.3, mistake=0.5))
    labels = np.array([tie.label(np.array([d]), np.array([0.0]), rng) for d in diffs])
    assert abs((labels == 0.5).mean() - 0.3) < 0.015  # P(|d| < 0.3), d ~ U(-1, 1)
    assert ((labels == 0.5) == (np.abs(diffs) < 0.3)).all()  # a tie overrides a mistake
    skip = SyntheticRater("s", RaterKnobs(skip_threshold=0.0))
    a, b = rng.uniform(-1, 1, 20000), rng.uniform(-1, 1, 20000)
    out = [skip.label(np.array([x]), np.array([y]), rng) for x, y in zip(a, b, strict=True)]
    skipped = np.array([o is None for o in out])
    assert abs(skipped.mean() - 0.25) < 0.01  # both returns below 0
    assert (skipped == (np.maximum(a, b) < 0)).all()


def test_rater_rationality_and_myopia():
    rater = SyntheticRater("b", RaterKnobs(beta=1.0))
    labels = np.array(_draws(rater, np.array([1.0]), np.array([0.0]), 20000, seed=2))
    assert abs(labels.mean() - 1 / (1 + math.exp(-1))) < 0.01
    early, late = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.9])
    assert _draws(SyntheticRater("f"), early, late, 1) == [1.0]  # gamma 1: sums compare
    myopic = SyntheticRater("m", RaterKnobs(gamma=0.5))  # 0.25 * 1.0 < 0.9
    assert _draws(myopic, early, late, 1) == [0.0]
    assert myopic.returns(early) == (1.0, 0.25)
    for bad in ({"beta": 0.0}, {"gamma": 0.0}, {"gamma": 1.5}, {"mistake": -0.1}):
        with pytest.raises(ValueError):
            RaterKnobs(**bad)


# ------------------------------------------------------------- judgement source, aggregate
def _scores():
    g = np.random.default_rng(5)
    return {f"s{i}": g.normal(size=35) for i in range(6)}


def _pairs(keys):
    return [Pair(f"p{k}", f"s{a}", f"s{b}") for k, (a, b) in keys]


def test_synthetic_source_implements_the_protocol_and_resumes_from_its_state():
    raters = [
        SyntheticRater("a", RaterKnobs(beta=2.0)),
        SyntheticRater("b", RaterKnobs(mistake=0.3)),
    ]
    first = _pairs([(0, (0, 1)), (1, (2, 3))])
    later = _pairs([(2, (4, 5)), (3, (1, 4)), (4, (0, 5))])
    src = SyntheticSource(_scores(), raters, np.random.default_rng(9), raters_per_pair=1)
    assert isinstance(src, JudgementSource)
    src.request(first)
    got = src.poll()
    assert [j.id for j in got] == [1, 2] and src.poll() == []
    state = json.loads(json.dumps(src.state_dict()))  # JSON-able, e.g. for a checkpoint
    src.request(later)
    rest = src.poll()
    resumed = SyntheticSource(_scores(), raters, np.random.default_rng(123), raters_per_pair=1)
    resumed.load_state_dict(state)
    resumed.request(later)
    assert resumed.poll() == rest
    assert [j.id for j in rest] == [3, 4, 5]
    # all raters by default, in rater order
    both = SyntheticSource(_scores(), raters, np.random.default_rng(0))
    both.request(first[:1])
    assert [(j.pair, j.rater) for j in both.poll()] == [("p0", "a"), ("p0", "b")]
    with pytest.raises(ValueError, match="no score"):
        both.request([Pair("x", "s0", "nope")])


def test_aggregate_is_the_mean_preference_optionally_weighted_by_gold_reliability():
    gold = Pair("g", "s0", "s1", is_gold=True, gold_preference=1.0)
    pairs = {"g": gold, "q": Pair("q", "s2", "s3")}
    js = [
        Judgement(1, "g", "good", 1.0),
        Judgement(2, "g", "bad", 0.0),
        Judgement(3, "q", "good", 1.0),
        Judgement(4, "q", "bad", 0.0),
        Judgement(5, "q", "meh", 0.5),
        Judgement(6, "only-skip", "good", None),
    ]
    assert aggregate(js) == {"g": 0.5, "q": 0.5}
    rel = gold_reliability(js, pairs)
    assert rel == {"good": 2 / 3, "bad": 1 / 3, "meh": 0.5}
    weighted = aggregate(js, rel)
    assert weighted["q"] == pytest.approx((2 / 3 * 1.0 + 0.5 * 0.5) / (2 / 3 + 1 / 3 + 0.5))
    # the same judgements in any arrival order: the same label, to the last bit (summed in
    # arrival order, these weights give two values)
    w = {"a": 0.1, "b": 0.2, "c": 0.3, "d": 0.7}
    answers = zip(w, (1.0, 0.5, 1.0, 0.0), strict=True)
    votes = [Judgement(i, "p", r, v) for i, (r, v) in enumerate(answers)]
    means = {aggregate(order, w)["p"] for order in itertools.permutations(votes)}
    assert len(means) == 1, means
    with pytest.raises(ValueError, match="gold"):
        Pair("x", "a", "b", is_gold=True)


# ----------------------------------------------------------------------------- score
def _step(k, pos, humans=((5.0, 5.0),), collision=False, goal=False):
    return RaterStep(
        step=k,
        t=0.25 * k,
        robot_position=pos,
        robot_radius=0.3,
        robot_heading=0.0,
        fov=math.pi / 2,
        goal=(10.0, 0.0),
        human_position=humans,
        human_radius=(0.3,) * len(humans),
        human_heading=(0.0,) * len(humans),
        human_visible=(True,) * len(humans),
        collision=collision,
        reached_goal=goal,
    )


def test_step_scores_terms_by_hand():
    w = ScoreWeights()
    smooth = [_step(k, (0.25 * k, 0.0)) for k in range(4)]
    t = step_scores(smooth, terms=True)
    assert t.shape == (4, len(TERMS))
    np.testing.assert_allclose(t[:, 0], [0.0, 0.25, 0.25, 0.25])  # progress, m
    np.testing.assert_allclose(t[:, 4], 0.0)  # constant velocity: nothing abrupt
    np.testing.assert_allclose(t[:, 5], -w.time)
    # a stop from 1 m/s: |dv| = 1 m/s, 0.75 above the free 0.25
    stop = [_step(0, (0.0, 0.0)), _step(1, (0.25, 0.0)), _step(2, (0.25, 0.0))]
    assert step_scores(stop, terms=True)[2, 4] == pytest.approx(-w.abrupt * 0.75)
    # a human 0.15 m from the robot's surface: half-way into the 0.3 m margin
    near = [_step(0, (0.0, 0.0), humans=((0.75, 0.0),), collision=True, goal=False)]
    tn = step_scores(near, terms=True)[0]
    assert tn[3] == pytest.approx(-w.intrusion * 0.5)
    assert tn[2] == -w.collision
    assert step_scores(near)[0] == pytest.approx(tn.sum())


# --------------------------------------------------------------- segments and relabel
@pytest.fixture(scope="module")
def small_set():
    return rollout_segments(
        3, np.random.default_rng(7), behaviours=("orca", "straight", "stop-go"), num_envs=4
    )


def test_rollout_segments_are_reproducible_and_hold_the_env_observation(small_set):
    ss = small_set
    assert len(ss) == 9 and ss.obs.shape == (9, 35, 35) and ss.actions.shape == (9, 35, 2)
    assert ss.behaviour.tolist() == [0] * 3 + [1] * 3 + [2] * 3
    again = rollout_segments(
        3, np.random.default_rng(7), behaviours=("orca", "straight", "stop-go"), num_envs=4
    )
    assert [s.segment_id for s in again.segments] == [s.segment_id for s in ss.segments]
    assert np.array_equal(again.obs, ss.obs) and np.array_equal(again.actions, ss.actions)
    spec = ObsSpec(5)
    for s, obs, act in zip(ss.segments, ss.obs, ss.actions, strict=True):
        assert len(s) == 35 and s.meta.source == "temporary"
        for k in (0, 17, 34):
            rec = s.records[k]
            np.testing.assert_array_equal(obs[k], spec.flatten(observation(rec.robot, rec.humans)))
            np.testing.assert_array_equal(act[k], np.asarray(rec.action, dtype=np.float32))
        assert [r.step for r in s.records] == list(range(s.meta.start_step, s.meta.start_step + 35))
    scores = segment_scores(ss.segments[0])
    assert scores.shape == (35,) and np.isfinite(scores).all()
    assert cut_windows(100, 35) == [30, 65] and cut_windows(20, 35) == []


def test_relabel_equals_predicting_row_by_row(small_set):
    feats = small_set.features()
    model = RewardEnsemble(35, 2, members=3, hidden=32, seed=2)
    got = segment_returns(model, feats)
    rows = feats.reshape(-1, 37)
    # two segments' rows one at a time (each predict call has a fixed cost)
    one_by_one = np.array([model.predict(r[None, :35], r[None, 35:])[0] for r in rows[:70]])
    np.testing.assert_allclose(
        got[:2], one_by_one.reshape(2, 35).astype(np.float64).sum(1), rtol=1e-5, atol=1e-5
    )
    # the buffers' bulk relabel gives the same rewards
    buf = ReplayBuffer(len(rows), 35, 2, name="EB")
    buf.add(
        rows[:, :35],
        rows[:, 35:],
        rows[:, :35],
        terminated=False,
        truncated=False,
        collision=False,
        goal=False,
        min_distance=np.inf,
        source=Source.TEMPORARY,
        episode=0,
        step=np.arange(len(rows)),
    )
    buf.relabel(model.as_reward_fn(), batch_size=100)
    np.testing.assert_allclose(buf.rewards[:70], one_by_one, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        buf.rewards.reshape(9, 35).astype(np.float64).sum(1), got, rtol=1e-5, atol=1e-5
    )
    # with the events as inputs: the buffer's events give the rows the fit saw
    ev_model = RewardEnsemble(35 + len(EVENT_FEATURES), 2, members=3, hidden=32, seed=3)
    ev_feats = small_set.features(inputs="observation+events")
    assert ev_feats.shape == (9, 35, 35 + len(EVENT_FEATURES) + 2)
    ev_buf = ReplayBuffer(len(rows), 35, 2, name="EB")
    arrays = [s.arrays() for s in small_set.segments]
    ev_buf.add(
        rows[:, :35],
        rows[:, 35:],
        rows[:, :35],
        terminated=False,
        truncated=False,
        collision=np.concatenate([a.collision for a in arrays]),
        goal=np.concatenate([a.goal for a in arrays]),
        min_distance=np.concatenate([a.min_distance for a in arrays]),
        source=Source.TEMPORARY,
        episode=0,
        step=np.arange(len(rows)),
    )
    ev_buf.relabel(inputs_reward_fn(ev_model, "observation+events"), batch_size=100)
    np.testing.assert_allclose(
        ev_buf.rewards.reshape(9, 35).astype(np.float64).sum(1),
        segment_returns(ev_model, ev_feats),
        rtol=1e-5,
        atol=1e-5,
    )
    per_member = segment_returns(model, feats, reduce="none")
    assert per_member.shape == (3, 9)
    np.testing.assert_allclose(per_member.mean(0), got, rtol=1e-6)


# --------------------------------------------------------------------------- learner
def _toy(n_seg=40, n_pairs=60, seed=0):
    g = np.random.default_rng(seed)
    feats = g.normal(size=(n_seg, 5, 4)).astype(np.float32)
    true = feats[..., 0].sum(-1)  # the return is the sum of the first input
    pairs = candidate_pairs(n_seg, n_pairs, g)
    prefs = (true[pairs[:, 0]] > true[pairs[:, 1]]).astype(np.float64)
    return feats, true, pairs, prefs


def test_learner_fits_is_reproducible_and_early_stopping_never_keeps_untrained_weights():
    feats, true, pairs, prefs = _toy()
    cfg = FitConfig(max_epochs=60, min_epochs=10, patience=5, val_fraction=0.3, min_val=5)

    def fit():
        model = RewardEnsemble(2, 2, members=3, hidden=16, seed=0)
        learner = RewardLearner(model, cfg)
        return model, learner, learner.fit(feats, pairs, prefs, np.random.default_rng(4))

    m1, l1, rep = fit()
    m2, _, _ = fit()
    for a, b in zip(m1.parameters(), m2.parameters(), strict=True):
        assert torch.equal(a, b)
    assert rep.val > 0 and rep.best_epoch >= cfg.min_epochs
    assert spearman(segment_returns(m1, feats), true) > 0.8
    # warm start: more labels appended, the split of the old ones kept
    feats2, _, pairs2, prefs2 = _toy(seed=0, n_pairs=90)
    split = l1.is_val.copy()
    rep2 = l1.fit(feats2, pairs2, prefs2, np.random.default_rng(5))
    assert rep2.labels == 90 and np.array_equal(l1.is_val[:60], split)
    with pytest.raises(ValueError, match="fewer"):
        l1.fit(feats, pairs[:10], prefs[:10], np.random.default_rng(0))


def test_metrics():
    assert spearman(np.array([1, 2, 3.0]), np.array([10, 20, 15.0])) == pytest.approx(0.5)
    assert collision_auc(np.array([3.0, 2.0, 1.0, 0.0]), np.array([0, 0, 1, 1], bool)) == 1.0
    assert collision_auc(np.array([1.0, 1.0]), np.array([0, 1], bool)) == 0.5


def test_learner_standardises_the_inputs_once_events_too_constant_columns_alone():
    feats, true, pairs, prefs = _toy()
    feats = feats * np.array([1.0, 5.0, 0.01, 1.0], dtype=np.float32) + 3.0
    feats[:, :, 1] = (feats[:, :, 1] > 3.0).astype(np.float32)  # a 0/1 column: an event
    feats[:, :, 2] = 7.0  # a constant column: nothing to scale by
    model = RewardEnsemble(2, 2, members=2, hidden=8, seed=0)
    learner = RewardLearner(model, FitConfig(max_epochs=3, min_epochs=0, min_val=1000))
    learner.fit(feats, pairs, prefs, np.random.default_rng(0))
    rows = feats[np.unique(pairs)].reshape(-1, 4).astype(np.float64)
    assert 0 < rows[:, 1].mean() < 1  # the event column has both values
    np.testing.assert_allclose(
        model.input_shift.numpy(), [*rows.mean(0)[:2], 0.0, rows[:, 3].mean()], rtol=1e-5
    )
    np.testing.assert_allclose(
        model.input_scale.numpy(), [*rows.std(0)[:2], 1.0, rows[:, 3].std()], rtol=1e-5
    )
    # the relabelling path reads the inputs as the fit did
    x = torch.as_tensor(feats[:3].reshape(-1, 4))
    np.testing.assert_allclose(
        model.predict(x[:, :2], x[:, 2:], reduce="none"),
        model(x[:, :2], x[:, 2:]).detach().numpy(),
        rtol=1e-5,
        atol=1e-6,
    )
    np.testing.assert_allclose(
        model.predict(x[:, :2], x[:, 2:], reduce="none", backend="aten"),
        model(x[:, :2], x[:, 2:]).detach().numpy(),
        rtol=1e-5,
        atol=1e-6,
    )
    # a warm-started refit keeps them (the learnt function does not move under it)
    before = model.input_shift.clone(), model.input_scale.clone()
    learner.fit(feats * 2, pairs, prefs, np.random.default_rng(1))
    assert torch.equal(model.input_shift, before[0]) and torch.equal(model.input_scale, before[1])
    # and they are part of the checkpointed state
    again = RewardLearner(RewardEnsemble(2, 2, members=2, hidden=8, seed=5))
    again.load_state_dict(learner.state_dict())
    assert torch.equal(again.model.input_scale, model.input_scale)
    with pytest.raises(ValueError, match="scale"):
        model.set_normalisation(np.zeros(4), np.array([1.0, 0.0, 1.0, 1.0]))


def test_event_features_by_hand():
    obs = np.zeros((3, 35), dtype=np.float32)
    obs[:, 4:6] = [0.0, 0.0]  # robot at the origin
    obs[:, 8:10] = [0.0, 4.0]  # goal straight ahead (+y)
    obs[:, 0:2] = [[0.0, 1.0], [0.0, 1.0], [1.0, 0.0]]  # velocity at the start of the step
    actions = np.array([[0.0, 1.0], [0.0, 0.0], [0.6, 0.8]], dtype=np.float32)
    ev = event_features(
        obs,
        actions,
        np.array([False, True, False]),
        np.array([False, False, True]),
        np.array([1.0, -0.1, np.inf]),
    )
    assert ev.shape == (3, len(EVENT_FEATURES)) and ev.dtype == np.float32
    col = {name: ev[:, k] for k, name in enumerate(EVENT_FEATURES)}
    np.testing.assert_allclose(col["collision"], [0, 1, 0])
    np.testing.assert_allclose(col["goal"], [0, 0, 1])
    np.testing.assert_allclose(col["min_distance"], [1.0, -0.1, 2.0])
    np.testing.assert_allclose(col["intrusion"], [0.0, 1.0, 0.0])
    np.testing.assert_allclose(col["goal_speed"], [1.0, 0.0, 0.8], atol=1e-6)
    np.testing.assert_allclose(col["speed_change"], [0.0, 1.0, np.hypot(0.4, 0.8)], atol=1e-6)
