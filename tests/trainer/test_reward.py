"""The reward interface (trainer.reward): the hand-crafted, the entropy and the learnt reward
implement it -- members, signatures, and what a call on a tiny batch returns."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
import torch

from envsim.scenarios import make_config
from trainer.buffers import ReplayBatch, ReplayBuffer, Source, crowdnav_reward, handcrafted_reward
from trainer.config import TrainConfig
from trainer.hybrid import EntropyReward, HandcraftedReward
from trainer.obs import ObsSpec
from trainer.preference.learn import inputs_reward_fn
from trainer.preference.loop import PreferenceReward
from trainer.preference.segments import EVENT_FEATURES
from trainer.reward import Events, Reward, RewardFn
from trainer.reward_model import RewardEnsemble

SPEC = ObsSpec(2)
N = 40  # rows stored
BATCH = 8


def _members(protocol: type) -> list[str]:
    return [
        name
        for name, value in vars(protocol).items()
        if callable(value) and (not name.startswith("_") or name == "__call__")
    ]


def _parameters(fn) -> list[tuple[str, inspect._ParameterKind]]:
    params = list(inspect.signature(fn).parameters.values())
    if params and params[0].name == "self":
        params = params[1:]
    return [(p.name, p.kind) for p in params]


def assert_implements(obj, protocol: type) -> None:
    """``obj`` has every member of ``protocol`` (runtime_checkable) with the protocol's
    parameters (names and kinds) -- what isinstance alone does not check."""
    assert isinstance(obj, protocol), f"{type(obj).__name__} is not a {protocol.__name__}"
    for name in _members(protocol):
        got = obj if name == "__call__" else getattr(obj, name)
        want = getattr(protocol, name)
        assert _parameters(got) == _parameters(want), f"{type(obj).__name__}.{name}"


def _rows(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "obs": rng.normal(size=(n, SPEC.dim)).astype(np.float32),
        "actions": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        "next_obs": rng.normal(size=(n, SPEC.dim)).astype(np.float32),
        "collision": rng.random(n) < 0.1,
        "goal": rng.random(n) < 0.1,
        "min_distance": rng.uniform(0, 1, n).astype(np.float32),
        "terminated": np.zeros(n, bool),
        "truncated": np.zeros(n, bool),
        "source": np.full(n, Source.POLICY, np.int8),
        "episode": np.arange(n, dtype=np.int64) // 10,
        "step": (np.arange(n) % 10).astype(np.int32),
    }


def _events(rows: dict[str, np.ndarray]) -> Events:
    return Events(*(rows[f] for f in Events._fields))


def _learnt() -> PreferenceReward:
    cfg = TrainConfig(
        algo="apl", humans=SPEC.num_humans, reward_hidden=16, reward_epochs=2, heldout_segments=0
    )
    reward = PreferenceReward(cfg, SPEC, make_config("fapl").fov)
    # one refit on 4 judged pairs of 3-step segments, as a preference round does
    rng = np.random.default_rng(1)
    features = rng.normal(size=(6, 3, reward.model.obs_dim + 2)).astype(np.float32)
    pairs = np.array([[0, 1], [2, 3], [4, 5], [1, 2]])
    reward.learner.fit(features, pairs, np.array([1.0, 0.0, 0.5, 1.0]), rng)
    reward.fitted = True
    return reward


TRAINING_REWARDS = {
    "handcrafted": lambda: HandcraftedReward(make_config("fapl", humans=SPEC.num_humans)),
    "entropy": lambda: EntropyReward(SPEC, k=3, reference_size=16),
    "learnt": _learnt,
}


@pytest.mark.parametrize("kind", sorted(TRAINING_REWARDS))
def test_each_training_reward_implements_the_reward_protocol(kind):
    torch.manual_seed(0)
    reward = TRAINING_REWARDS[kind]()
    assert_implements(reward, Reward)
    assert reward.name == kind  # TrainConfig.reward's word for it
    rows = _rows(N)
    columns = {k: v for k, v in rows.items() if k not in ("obs", "actions", "next_obs")}
    labels = reward.label(rows["obs"], rows["actions"], rows["next_obs"], **columns)
    if labels is not None:
        assert labels.shape == (N,) and labels.dtype == np.float32
        assert np.isfinite(labels).all()
    buf = ReplayBuffer(100, SPEC.dim, 2, name="EB")
    buf.add(rows["obs"], rows["actions"], rows["next_obs"], rewards=labels, **columns)
    reward.prepare([buf])
    batch, extra = reward.sample([buf], BATCH, np.random.default_rng(2))
    assert isinstance(batch, ReplayBatch)
    assert batch.obs.shape == (BATCH, SPEC.dim) and batch.actions.shape == (BATCH, 2)
    assert batch.rewards.shape == (BATCH,) and batch.rewards.dtype == torch.float32
    assert torch.isfinite(batch.rewards).all()
    assert all(isinstance(k, str) and isinstance(v, float) for k, v in extra.items())
    # the checkpointed state loads into a fresh reward of the same kind
    fresh = TRAINING_REWARDS[kind]()
    fresh.load_state_dict(reward.state_dict())
    again, _ = fresh.sample([buf], BATCH, np.random.default_rng(2))
    if kind != "entropy":  # the entropy's running scale moved on with the first sample
        assert torch.equal(again.rewards, batch.rewards)


def _ensemble(extra_inputs: int = 0) -> RewardEnsemble:
    return RewardEnsemble(SPEC.dim + extra_inputs, 2, members=2, hidden=8, seed=0)


ROW_REWARDS = {
    "handcrafted": lambda: handcrafted_reward(make_config("fapl", humans=SPEC.num_humans)),
    "crowdnav": lambda: crowdnav_reward(make_config("crowdnav", humans=SPEC.num_humans)),
    "learnt": lambda: _ensemble().as_reward_fn(),
    "learnt, with events": lambda: inputs_reward_fn(
        _ensemble(len(EVENT_FEATURES)), "observation+events"
    ),
    "learnt, events only": lambda: inputs_reward_fn(
        RewardEnsemble(len(EVENT_FEATURES), 2, members=2, hidden=8, seed=0), "events"
    ),
}


@pytest.mark.parametrize("kind", sorted(ROW_REWARDS))
def test_each_row_reward_implements_the_reward_fn_protocol(kind):
    fn = ROW_REWARDS[kind]()
    assert_implements(fn, RewardFn)
    rows = _rows(N)
    out = fn(rows["obs"], rows["actions"], rows["next_obs"], _events(rows))
    assert isinstance(out, np.ndarray) and out.shape == (N,) and out.dtype == np.float32
    assert np.isfinite(out).all()
    columns = {k: v for k, v in rows.items() if k not in ("obs", "actions", "next_obs")}
    buf = ReplayBuffer(100, SPEC.dim, 2, name="EB")
    buf.add(rows["obs"], rows["actions"], rows["next_obs"], rewards=None, **columns)
    assert buf.relabel(fn, batch_size=16) == N
    np.testing.assert_array_equal(buf.rewards[:N], out)


def test_the_two_levels_are_told_apart():
    """The entropy reward is no row reward (it depends on the buffer at update time), and a
    row reward alone is no training reward."""
    assert not isinstance(EntropyReward(SPEC, k=3, reference_size=16), RewardFn)
    assert not isinstance(handcrafted_reward(make_config("fapl")), Reward)

    class NoSample:
        name = "handcrafted"

        def prepare(self, buffers): ...
        def label(self, obs, actions, next_obs, **events): ...
        def state_dict(self): ...
        def load_state_dict(self, state): ...

    assert not isinstance(NoSample(), Reward)

    class WrongLabel(NoSample):
        def label(self, obs, actions, **events): ...  # next_obs missing
        def sample(self, buffers, batch_size, rng): ...

    assert isinstance(WrongLabel(), Reward)  # isinstance checks names only ...
    with pytest.raises(AssertionError, match="WrongLabel.label"):
        assert_implements(WrongLabel(), Reward)  # ... the signature check catches it
