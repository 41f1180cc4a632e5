"""Replay buffers EB/B: bulk relabelling, unlabelled expert rows, EB <- EB U B, union sampling."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from envsim.scenarios import make_config
from trainer.buffers import (
    ReplayBatch,
    ReplayBuffer,
    Source,
    crowdnav_reward,
    handcrafted_reward,
    reward_function,
    sample_union,
)
from trainer.reward import Events

OBS, ACT = 5, 2


def fill(
    buf: ReplayBuffer, n: int, start: int = 0, rewards=True, source=Source.EXPLORATION
) -> None:
    """Rows whose content encodes their global index i = start..start+n-1."""
    i = np.arange(start, start + n, dtype=np.float32)
    obs = np.repeat(i[:, None], OBS, axis=1)
    buf.add(
        obs,
        np.stack([i, -i], axis=1),
        obs + 0.5,
        terminated=(i % 7 == 0),
        truncated=(i % 5 == 0),
        collision=(i % 7 == 0),
        goal=False,
        min_distance=np.full(n, np.inf),
        source=source,
        episode=(i // 10).astype(np.int64),
        step=(i % 10).astype(np.int32),
        rewards=i * 10.0 if rewards else None,
    )


def test_add_len_and_ring_overwrite():
    buf = ReplayBuffer(8, OBS, ACT, name="EB")
    assert len(buf) == 0
    fill(buf, 5)
    assert len(buf) == 5 and not buf.full
    fill(buf, 5, start=5)  # wraps: rows 8, 9 overwrite rows 0, 1
    assert len(buf) == 8 and buf.full and buf.pos == 2
    np.testing.assert_array_equal(buf.obs[:, 0], [8, 9, 2, 3, 4, 5, 6, 7])
    state = buf.state_dict()  # the physical layout, not oldest first
    assert state["obs"][:, 0].tolist() == [8, 9, 2, 3, 4, 5, 6, 7]
    assert (state["pos"], state["full"]) == (2, True)


def test_add_validates_input():
    buf = ReplayBuffer(4, OBS, ACT, name="EB")
    kw = dict(
        terminated=False,
        truncated=False,
        collision=False,
        goal=False,
        min_distance=1.0,
        source=0,
        episode=0,
        step=0,
    )
    with pytest.raises(ValueError, match="EB: obs"):
        buf.add(np.zeros((2, OBS + 1)), np.zeros((2, ACT)), np.zeros((2, OBS + 1)), **kw)
    with pytest.raises(ValueError, match="actions contains NaN"):
        buf.add(np.zeros(OBS), [np.nan, 0.0], np.zeros(OBS), **kw)
    with pytest.raises(ValueError, match="source"):
        buf.add(np.zeros(OBS), np.zeros(ACT), np.zeros(OBS), **{**kw, "source": 9})
    with pytest.raises(ValueError, match="terminated must be boolean"):
        buf.add(np.zeros(OBS), np.zeros(ACT), np.zeros(OBS), **{**kw, "terminated": 2})
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(0, OBS)
    assert len(buf) == 0


@pytest.mark.parametrize("batch_size", [1, 3, 4, 10, 11, 1000])
def test_relabel_recomputes_every_row_in_chunks(batch_size):
    buf = ReplayBuffer(10, OBS, ACT)
    fill(buf, 7)
    fill(buf, 6, start=7)  # wrapped ring: physical rows hold 10,11,12,3,...,9
    chunks = []

    def fn(obs, actions, next_obs, events: Events):
        chunks.append(len(obs))
        # Depends on every argument, so a misaligned chunk would show.
        return (
            obs[:, 0] * 100 + actions[:, 1] + next_obs[:, 1] + events.episode + events.step * 0.01
        )

    assert buf.relabel(fn, batch_size=batch_size) == 10
    expected_chunks = [min(batch_size, 10 - s) for s in range(0, 10, batch_size)]
    assert chunks == expected_chunks
    i = buf.obs[:, 0]
    expected = i * 100 - i + i + 0.5 + (i // 10) + (i % 10) * 0.01
    np.testing.assert_allclose(buf.rewards, expected.astype(np.float32), rtol=1e-6)
    assert buf.has_reward.all()


def test_relabel_rejects_bad_reward_functions():
    buf = ReplayBuffer(6, OBS, ACT, name="B")
    fill(buf, 6)
    with pytest.raises(ValueError, match=r"B: reward_fn returned shape \(3,\) for 6 rows"):
        buf.relabel(lambda o, a, n, e: np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):
        buf.relabel(lambda o, a, n, e: np.full(len(o), np.nan))


def test_unlabelled_expert_rows_cannot_be_sampled_until_relabelled():
    rng = np.random.default_rng(0)
    eb = ReplayBuffer(20, OBS, ACT, name="EB")
    fill(eb, 10, rewards=False, source=Source.EXPERT)
    assert eb.num_unlabelled == 10 and np.isnan(eb.rewards[:10]).all()
    with pytest.raises(ValueError, match="EB: .*no reward"):
        eb.sample(4, rng)
    eb.relabel(handcrafted_reward(make_config("fapl")))
    assert eb.num_unlabelled == 0
    batch = eb.sample(4, rng)
    assert torch.isfinite(batch.rewards).all()


def test_sample_shapes_and_termination_apart_from_truncation():
    buf = ReplayBuffer(50, OBS, ACT)
    fill(buf, 50)
    batch = buf.sample(64, np.random.default_rng(1))
    assert isinstance(batch, ReplayBatch)
    assert batch.obs.shape == (64, OBS) and batch.next_obs.shape == (64, OBS)
    assert batch.actions.shape == (64, ACT) and batch.rewards.shape == (64,)
    assert all(t.dtype == torch.float32 for t in batch)
    i = batch.obs[:, 0]
    torch.testing.assert_close(batch.rewards, i * 10)
    torch.testing.assert_close(batch.next_obs, batch.obs + 0.5)
    torch.testing.assert_close(batch.terminations, (i % 7 == 0).float())
    torch.testing.assert_close(batch.truncations, (i % 5 == 0).float())
    again = buf.sample(64, np.random.default_rng(1))
    assert torch.equal(again.obs, batch.obs)  # the rng decides everything


def test_move_into_appends_oldest_first_and_empties_the_source():
    eb = ReplayBuffer(30, OBS, ACT, name="EB")
    b = ReplayBuffer(6, OBS, ACT, name="B")
    fill(eb, 4, start=100, rewards=False, source=Source.EXPERT)
    fill(b, 5, source=Source.TEMPORARY)
    fill(b, 4, start=5, source=Source.TEMPORARY)  # wrapped: B holds 3..8
    assert b.move_into(eb) == 6
    assert len(b) == 0 and b.pos == 0 and not b.full
    assert len(eb) == 10
    np.testing.assert_array_equal(eb.obs[:10, 0], [100, 101, 102, 103, 3, 4, 5, 6, 7, 8])
    np.testing.assert_array_equal(eb.has_reward[:10], [False] * 4 + [True] * 6)
    np.testing.assert_array_equal(eb.source[4:10], Source.TEMPORARY)
    np.testing.assert_array_equal(eb.episode[4:10], [0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(eb.step[4:10], [3, 4, 5, 6, 7, 8])
    small = ReplayBuffer(2, OBS, ACT, name="small")
    fill(b, 3)
    with pytest.raises(ValueError, match="small .*cannot hold 3"):
        b.move_into(small)
    with pytest.raises(ValueError, match="itself"):
        b.move_into(b)


def test_sample_union_draws_each_row_equally_likely():
    eb = ReplayBuffer(300, OBS, ACT, name="EB")
    b = ReplayBuffer(100, OBS, ACT, name="B")
    fill(eb, 300)
    fill(b, 100, start=1000)
    batch = sample_union([eb, b], 20000, np.random.default_rng(2))
    from_b = (batch.obs[:, 0] >= 1000).float().mean().item()
    assert abs(from_b - 0.25) < 0.015  # 100 of 400 rows
    torch.testing.assert_close(batch.rewards, batch.obs[:, 0] * 10)  # rows stay whole
    with pytest.raises(ValueError, match="empty"):
        sample_union([ReplayBuffer(3, OBS, ACT)], 2, np.random.default_rng(0))


def test_state_dict_round_trip():
    buf = ReplayBuffer(8, OBS, ACT, name="EB")
    fill(buf, 6)
    fill(buf, 5, start=6)
    other = ReplayBuffer(8, OBS, ACT, name="EB")
    other.load_state_dict(buf.state_dict())
    assert len(other) == len(buf) == 8 and other.full and other.pos == buf.pos == 3
    mine, theirs = buf.state_dict(), other.state_dict()
    assert mine.keys() == theirs.keys()
    for key, value in mine.items():
        np.testing.assert_array_equal(theirs[key], value, err_msg=key)
    assert mine["obs"][:, 0].tolist() == [8, 9, 10, 3, 4, 5, 6, 7]  # as stored
    fill(buf, 2, start=11)  # both go on writing into the same rows
    fill(other, 2, start=11)
    np.testing.assert_array_equal(other.obs, buf.obs)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(9, OBS, ACT).load_state_dict(buf.state_dict())
    bad = dict(buf.state_dict(), full=False)
    with pytest.raises(ValueError, match="inconsistent"):
        ReplayBuffer(8, OBS, ACT).load_state_dict(bad)


@pytest.mark.parametrize("adds", [3, 8, 11, 16, 19])
def test_sampling_after_a_round_trip_draws_the_same_rows(adds):
    """The issue's case (8 rows after 11 adds) and around it: before, at and past a wrap."""
    buf = ReplayBuffer(8, OBS, ACT, name="EB")
    for start in range(0, adds, 5):
        fill(buf, min(5, adds - start), start=start)
    other = ReplayBuffer(8, OBS, ACT, name="EB")
    other.load_state_dict(buf.state_dict())
    a = buf.sample(64, np.random.default_rng(5))
    b = other.sample(64, np.random.default_rng(5))
    for name, x, y in zip(ReplayBatch._fields, a, b, strict=True):
        assert torch.equal(x, y), name
    rng_a, rng_b = np.random.default_rng(6), np.random.default_rng(6)
    small = ReplayBuffer(5, OBS, ACT, name="B")
    fill(small, 4, start=100)
    fill(small, 3, start=104)  # wrapped too
    small_copy = ReplayBuffer(5, OBS, ACT, name="B")
    small_copy.load_state_dict(small.state_dict())
    u = sample_union([buf, small], 64, rng_a)
    v = sample_union([other, small_copy], 64, rng_b)
    for name, x, y in zip(ReplayBatch._fields, u, v, strict=True):
        assert torch.equal(x, y), name


def test_old_format_state_oldest_first_still_loads():
    buf = ReplayBuffer(8, OBS, ACT, name="EB")
    fill(buf, 6)
    fill(buf, 5, start=6)
    state = buf.state_dict()
    order = np.r_[buf.pos : buf.capacity, 0 : buf.pos]
    old = {k: (v[order] if isinstance(v, np.ndarray) else v) for k, v in state.items()}
    del old["pos"], old["full"]
    other = ReplayBuffer(8, OBS, ACT, name="EB")
    other.load_state_dict(old)
    assert other.full and other.pos == 0
    np.testing.assert_array_equal(other.obs[:, 0], np.arange(3, 11))


def _events(collision, goal, d) -> Events:
    n = len(d)
    return Events(
        np.asarray(collision, bool),
        np.asarray(goal, bool),
        np.asarray(d, np.float32),
        np.zeros(n, bool),
        np.zeros(n, bool),
        np.zeros(n, np.int8),
        np.zeros(n, np.int64),
        np.zeros(n, np.int32),
    )


def test_handcrafted_reward_is_eq_1():
    ev = _events(
        collision=[1, 0, 0, 0, 0, 0, 1],
        goal=[0, 0, 1, 1, 0, 0, 1],
        d=[0.0, 0.1, 0.1, 0.5, 0.2, np.inf, 0.05],
    )
    z = np.zeros((7, 1), np.float32)
    r = handcrafted_reward(make_config("fapl"))(z, z, z, ev)
    # collision; discomfort -0.1 + d/2; discomfort before goal (Eq. 1's order); goal; d = 0.2
    # is not < 0.2; nothing; collision beats everything.
    np.testing.assert_allclose(r, [-0.25, -0.05, -0.05, 1.0, 0.0, 0.0, -0.25], atol=1e-7)
    assert r.dtype == np.float32


def test_crowdnav_reward_rules():
    ev = _events(collision=[1, 0, 0, 0, 1], goal=[0, 1, 0, 0, 0], d=[-0.1, 0.1, 0.1, 0.5, -0.1])
    ev = ev._replace(truncated=np.array([0, 0, 0, 0, 1], bool))
    z = np.zeros((5, 1), np.float32)
    r = crowdnav_reward(make_config("crowdnav"))(z, z, z, ev)
    # collision; goal beats discomfort; discomfort scaled by dt; nothing; time-out beats all
    np.testing.assert_allclose(r, [-0.25, 1.0, -0.0125, 0.0, 0.0], atol=1e-7)


def test_reward_function_lookup():
    cfg = make_config("fapl")
    ev = _events(collision=[0, 0], goal=[1, 0], d=[0.5, 0.1])
    z = np.zeros((2, 1), np.float32)
    got = reward_function("handcrafted", cfg)(z, z, z, ev)
    np.testing.assert_array_equal(got, handcrafted_reward(cfg)(z, z, z, ev))
    with pytest.raises(ValueError, match="reward: unknown reward 'learnt'"):
        reward_function("learnt", cfg)


@pytest.mark.parametrize("preset", ["fapl", "crowdnav"])
def test_relabelled_rewards_follow_the_scenario_configs_constants(preset):
    """A preset with another discomfort distance (and time step) relabels accordingly."""
    make = handcrafted_reward if preset == "fapl" else crowdnav_reward
    d = np.array([0.1, 0.3, 0.5, 0.5], np.float32)
    ev = _events(collision=[0, 0, 0, 0], goal=[0, 0, 0, 1], d=d)
    z = np.zeros((4, 1), np.float32)
    default = make(make_config(preset))(z, z, z, ev)
    wide = make(make_config(preset, discomfort_dist=0.4, time_step=0.1))(z, z, z, ev)
    dt = 1.0 if preset == "fapl" else 0.1
    d64 = d.astype(np.float64)
    # 0.3 m is no discomfort at 0.2 m but is at 0.4 m; the goal row keeps its +1 (fapl:
    # 0.5 m is beyond both distances)
    np.testing.assert_array_equal(
        wide, np.float32([(d64[0] - 0.4) * 0.5 * dt, (d64[1] - 0.4) * 0.5 * dt, 0.0, 1.0])
    )
    assert default[1] == 0.0 and wide[1] < 0
    buf = ReplayBuffer(8, 1, 1)
    buf.add(
        z,
        z[:, :1],
        z,
        terminated=ev.terminated,
        truncated=ev.truncated,
        collision=ev.collision,
        goal=ev.goal,
        min_distance=d,
        source=Source.POLICY,
        episode=0,
        step=np.arange(4, dtype=np.int32),
    )
    buf.relabel(make(make_config(preset, discomfort_dist=0.4, time_step=0.1)))
    np.testing.assert_array_equal(buf.rewards[:4], wide)


@pytest.mark.parametrize(("preset", "name"), [("fapl", "handcrafted"), ("crowdnav", "crowdnav")])
def test_event_rewards_match_the_env(preset, name):
    """Relabelling stored events reproduces the env's own rewards (Eq. 1 / CrowdNav's)."""
    import envsim.env as env_mod
    from trainer.obs import ObsSpec

    env = env_mod.CrowdEnv(preset=preset, humans=5)
    spec = ObsSpec.from_space(env.observation_space)
    rng = np.random.default_rng(0)
    buf = ReplayBuffer(2000, spec.dim, 2)
    env_rewards = []
    obs, _ = env.reset(seed=3)
    episode = 0
    while len(buf) < 600:
        # Head for the goal with noise so goals, discomfort and collisions all happen.
        r = obs["robot"]
        to_goal = r[8:10] - r[4:6]
        action = (to_goal / max(np.linalg.norm(to_goal), 1e-6) + rng.normal(0, 0.5, 2)).astype(
            np.float32
        )
        nxt, reward, term, trunc, info = env.step(action)
        buf.add(
            spec.flatten(obs),
            action,
            spec.flatten(nxt),
            terminated=term,
            truncated=trunc,
            collision=info["collision"],
            goal=info["goal"],
            min_distance=info["min_distance"],
            source=Source.POLICY,
            episode=episode,
            step=info["steps"] - 1,
        )
        env_rewards.append(reward)
        obs = nxt
        if term or trunc:
            episode += 1
            obs, _ = env.reset(seed=3 + episode)
    buf.relabel(reward_function(name, env.config), batch_size=97)
    np.testing.assert_allclose(buf.rewards[: len(buf)], np.float32(env_rewards), atol=1e-6)
    assert buf.collision.any() and buf.goal.any() and (buf.min_distance < 0.2).any()
    assert (buf.rewards[: len(buf)] != 0).any()
