"""Hybrid experience learning: demonstrations into EB without reward, the B/EB schedule of
curious exploration, the entropy and handcrafted rewards as the loop applies them."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tiny import tiny_config

from envsim.scenarios import make_config
from trainer.buffers import ReplayBuffer, Source, reward_function
from trainer.checkpoint import load_checkpoint
from trainer.config import TrainConfig
from trainer.demos import write_jsonl
from trainer.entropy import knn_state_entropy
from trainer.expert import generate_demonstrations
from trainer.hybrid import (
    EntropyReward,
    HandcraftedReward,
    demonstrations_for,
    destination,
    store_demonstrations,
)
from trainer.logging import read_metrics
from trainer.obs import ObsSpec
from trainer.train import train


def tiny(tmp_path, **kw) -> TrainConfig:
    base = dict(episodes=6, demos=2, buffer_capacity=5000, eval_every=0, log_every=5)
    return tiny_config(tmp_path / "run", **{**base, **kw})


def test_schedule_first_temporary_episodes_go_to_b():
    dests = [destination("entropy", e, 1000) for e in range(3000)]
    assert all(d.buffer == "B" and d.source == Source.TEMPORARY for d in dests[:1000])
    assert all(d.buffer == "EB" and d.source == Source.EXPLORATION for d in dests[1000:])
    assert {destination("handcrafted", e, 1000) for e in (0, 999, 5000)} == {
        destination("handcrafted", 0, 0)
    }
    assert destination("handcrafted", 0, 1000).source == Source.POLICY


@pytest.fixture(scope="module")
def demos():
    return generate_demonstrations(4, humans=3, seed=9, num_envs=4)


def test_demonstrations_enter_eb_without_reward(demos):
    spec = ObsSpec(3)
    eb = ReplayBuffer(2000, spec.dim, name="EB")
    n = store_demonstrations(eb, demos, spec, first_episode=10)
    assert n == len(eb) == sum(len(d) for d in demos)
    assert not eb.has_reward[:n].any() and np.isnan(eb.rewards[:n]).all()
    assert (eb.source[:n] == Source.EXPERT).all()
    assert sorted(set(eb.episode[:n].tolist())) == [10, 11, 12, 13]
    HandcraftedReward(make_config("fapl", humans=3)).prepare(
        [eb]
    )  # with the handcrafted reward: Eq. 1 labels
    assert eb.has_reward[:n].all()
    expected = np.array([r.reward for d in demos for r in d.steps], np.float32)
    np.testing.assert_allclose(eb.rewards[:n], expected, atol=1e-6)  # the env's own Eq. 1
    small = ReplayBuffer(10, spec.dim, name="EB")
    with pytest.raises(ValueError, match="buffer_capacity"):
        store_demonstrations(small, demos, spec)


def test_curious_exploration_fills_b_then_eb(tmp_path):
    cfg = tiny(tmp_path, reward="entropy", exploration_episodes=8, temporary_episodes=3)
    result = train(cfg)
    ck = load_checkpoint(cfg.out)
    eb, b = ck.buffers["EB"], ck.buffers["B"]
    online_ep_eb = eb["episode"][eb["source"] == Source.EXPLORATION] - 2  # 2 demos come first
    assert set(b["episode"].tolist()) == {2, 3, 4}  # online episodes 0, 1, 2
    assert (b["source"] == Source.TEMPORARY).all()
    assert online_ep_eb.min() >= 3
    assert (eb["source"] == Source.EXPERT).sum() == eb["episode"][
        eb["source"] == Source.EXPERT
    ].size
    # exploration experience is stored without reward (computed per minibatch)
    assert not eb["has_reward"].any() and not b["has_reward"].any()
    assert (
        len(eb["obs"]) + len(b["obs"]) == result.global_step + (eb["source"] == Source.EXPERT).sum()
    )
    keys = {k for _, k, _ in read_metrics(cfg.out)}
    assert {"charts/entropy_reward", "charts/entropy_raw", "charts/entropy_scale"} <= keys


@pytest.mark.parametrize("preset", ["fapl", "crowdnav"])
def test_handcrafted_run_labels_every_row_with_its_presets_reward(tmp_path, preset):
    """Eq. 1 on fapl, CrowdNav's reward on crowdnav: what the env itself returns."""
    cfg = tiny(tmp_path, reward="handcrafted", preset=preset)
    train(cfg)
    eb = load_checkpoint(cfg.out).buffers["EB"]
    assert eb["has_reward"].all()
    assert set(np.unique(eb["source"]).tolist()) == {int(Source.EXPERT), int(Source.POLICY)}
    buf = ReplayBuffer(len(eb["obs"]), eb["obs"].shape[1])
    eb_state = dict(eb, capacity=buf.capacity)
    buf.load_state_dict(eb_state)
    rows = slice(0, len(buf))
    np.testing.assert_array_equal(
        eb["rewards"],
        reward_function(
            "handcrafted" if preset == "fapl" else "crowdnav",
            make_config(cfg.preset, humans=cfg.humans),
        )(None, None, None, buf.events(rows)),
    )
    # the labels of online episodes add up to the env's episodic return (Eq. 1 both ways)
    returns = [v for _, k, v in read_metrics(cfg.out) if k == "charts/episodic_return"]
    policy = eb["source"] == Source.POLICY
    ends = policy & (eb["terminated"] | eb["truncated"])
    sums = [eb["rewards"][policy & (eb["episode"] == e)].sum() for e in eb["episode"][ends]]
    np.testing.assert_allclose(sorted(sums), sorted(returns[: len(sums)]), atol=1e-5)


def test_entropy_reward_matches_a_brute_force_reference():
    spec = ObsSpec(3)
    rng = np.random.default_rng(0)
    eb = ReplayBuffer(500, spec.dim, name="EB")
    b = ReplayBuffer(100, spec.dim, name="B")
    for buf, n in ((eb, 300), (b, 80)):
        o = rng.normal(size=(n, spec.dim)).astype(np.float32)
        o[:, spec.mask_slice] = rng.integers(0, 2, (n, 3))
        buf.add(
            o,
            rng.uniform(-1, 1, (n, 2)),
            o + 0.1,
            terminated=False,
            truncated=False,
            collision=False,
            goal=False,
            min_distance=1.0,
            source=Source.EXPLORATION,
            episode=0,
            step=0,
        )
    for reference_size in (10_000, 50):  # the whole union, then a sample of it
        reward = EntropyReward(spec, k=3, reference_size=reference_size)
        draw_rng = np.random.default_rng(5)
        batch, extra = reward.sample([eb, b], 16, draw_rng)
        # replay the draws: same minibatch rows, same reference set
        again = np.random.default_rng(5)
        draw = again.integers(0, 380, 16)
        union_next = np.concatenate([eb.next_obs[:300], b.next_obs[:80]])
        ref = (
            np.arange(380)
            if reference_size >= 380
            else np.sort(again.choice(380, 50, replace=False))
        )
        np.testing.assert_array_equal(batch.next_obs.numpy(), union_next[draw])
        feats = reward.fn.features
        q, r = feats(union_next[draw]).double(), feats(union_next[ref]).double()
        expected = []
        for i, g in enumerate(draw):
            d = torch.linalg.vector_norm(r - q[i], dim=1)
            d[ref == g] = float("inf")  # never its own neighbour
            expected.append(torch.log(1 + torch.sort(d).values[:3].mean()))
        raw = torch.stack(expected).float()
        np.testing.assert_allclose(extra["charts/entropy_raw"], raw.mean().item(), rtol=1e-5)
        np.testing.assert_allclose(
            batch.rewards.numpy(), (raw / reward.fn.stats.std).numpy(), rtol=1e-5
        )
        assert reward.fn.stats.count > 16 - 1
        assert knn_state_entropy(q.float(), r.float(), 1).shape == (16,)


def test_entropy_updates_bootstrap_through_collision_and_goal_ends_unless_told():
    """The entropy reward is >= 0: a terminal end would cost the novelty still to come, so
    by default its minibatches carry no terminations (time-outs stay truncations)."""
    spec = ObsSpec(3)
    rng = np.random.default_rng(1)
    buf = ReplayBuffer(200, spec.dim, name="EB")
    n = 120
    o = rng.normal(size=(n, spec.dim)).astype(np.float32)
    o[:, spec.mask_slice] = rng.integers(0, 2, (n, 3))
    ended = np.arange(n) % 10 == 9
    buf.add(
        o, rng.uniform(-1, 1, (n, 2)), o + 0.1, terminated=ended, truncated=np.arange(n) % 10 == 4,
        collision=ended, goal=False, min_distance=1.0, source=Source.EXPLORATION, episode=0,
        step=0,
    )  # fmt: skip
    batches = {
        ends: EntropyReward(spec, k=3, reference_size=50, ends=ends).sample(
            [buf], 64, np.random.default_rng(2)
        )[0]
        for ends in ("bootstrap", "terminal")
    }
    draw = np.random.default_rng(2).integers(0, n, 64)
    assert ended[draw].any()
    np.testing.assert_array_equal(batches["terminal"].terminations.numpy(), ended[draw])
    assert not batches["bootstrap"].terminations.any()
    for b in batches.values():
        np.testing.assert_array_equal(b.truncations.numpy(), (np.arange(n) % 10 == 4)[draw])
    np.testing.assert_array_equal(batches["bootstrap"].rewards, batches["terminal"].rewards)
    with pytest.raises(ValueError, match="ends"):
        EntropyReward(spec, k=3, reference_size=50, ends="never")


def test_recorded_demonstrations_must_match_the_run(tmp_path, demos):
    path = tmp_path / "d.jsonl"
    write_jsonl(path, demos)
    cfg = tiny(tmp_path, demos_from=str(path), demos=2)
    got = demonstrations_for(cfg, seed=0)
    assert got == demos[:2]
    with pytest.raises(
        ValueError, match="TrainConfig.demos_from.*3 humans; this run trains 'fapl' with 5"
    ):
        demonstrations_for(tiny(tmp_path, demos_from=str(path), humans=5), seed=0)
