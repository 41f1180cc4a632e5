"""Reward ensemble: the paper's architecture, and a fast predict equal to the plain forward."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from trainer import capability
from trainer.buffers import ReplayBuffer, Source
from trainer.reward_model import RewardEnsemble, choose_backend

OBS, ACT = 60, 2


def data(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(0, 3, (n, OBS)).astype(np.float32), rng.uniform(-1, 1, (n, ACT)).astype(
        np.float32
    )


HERE = capability.detect()
needs_onednn = pytest.mark.skipif(
    not HERE.onednn, reason=f"oneDNN's fused linear kernel does not run here: {HERE.describe()}"
)
needs_bf16 = pytest.mark.skipif(
    not HERE.bf16,
    reason=f"no native bfloat16 (avx512_bf16 / amx_bf16) on this CPU: {HERE.describe()};"
    " test_bf16_without_native_support_is_refused and the forced aten test stand in",
)


def reference(model: RewardEnsemble, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Each member as a plain nn.Sequential built from its weights (float64)."""
    x = torch.from_numpy(np.concatenate([obs, actions], 1)).double()
    outs = []
    for j in range(model.members):
        h = x
        for i, (w, b) in enumerate(zip(model.net.weights, model.net.biases, strict=True)):
            h = h @ w[j].double() + b[j, 0].double()
            if i < len(model.net.weights) - 1:
                h = torch.nn.functional.leaky_relu(h, 0.01)
        outs.append(torch.tanh(h[:, 0]))
    return torch.stack(outs).detach().numpy()


def test_architecture_is_three_hidden_layers_of_256_leaky_relu():
    model = RewardEnsemble(OBS, ACT)
    shapes = [tuple(w.shape) for w in model.net.weights]
    assert shapes == [(3, 62, 256), (3, 256, 256), (3, 256, 256), (3, 256, 1)]
    assert model.net.activation == "leaky_relu" and model.members == 3


@pytest.mark.parametrize("backend", ["aten", pytest.param("onednn", marks=needs_onednn)])
@pytest.mark.parametrize("chunk_size", [1, 7, 32768])
def test_predict_equals_the_member_networks(chunk_size, backend):
    model = RewardEnsemble(OBS, ACT, seed=1)
    obs, actions = data(50)
    ref = reference(model, obs, actions)
    members = model.predict(obs, actions, chunk_size=chunk_size, reduce="none", backend=backend)
    assert members.shape == (3, 50) and members.dtype == np.float32
    np.testing.assert_allclose(members, ref, rtol=1e-4, atol=1e-5)
    mean = model.predict(obs, actions, chunk_size=chunk_size, backend=backend)
    np.testing.assert_allclose(mean, ref.mean(0), rtol=1e-4, atol=1e-5)
    with torch.no_grad():
        fwd = model(torch.from_numpy(obs), torch.from_numpy(actions)).numpy()
    np.testing.assert_allclose(fwd, ref, rtol=1e-4, atol=1e-5)
    assert not np.allclose(members[0], members[1])  # members are independent


def check_bf16_approximates_fp32(backend: str) -> None:
    model = RewardEnsemble(OBS, ACT, seed=2)
    obs, actions = data(2000, seed=3)
    exact = model.predict(obs, actions)
    approx = model.predict(obs, actions, precision="bf16", backend=backend)
    err = np.abs(approx - exact).max()
    assert 0 < err < 0.05
    with pytest.raises(ValueError, match="precision"):
        model.predict(obs, actions, precision="fp16")


def test_bf16_is_an_explicit_approximation_forced_on_aten():
    """Runs on every CPU: where bf16 is not native, aten emulates it (what forcing allows)."""
    with capability.forced(bf16=True):
        check_bf16_approximates_fp32("aten")


@needs_bf16
@pytest.mark.parametrize("backend", ["auto", "onednn"])
def test_bf16_oneDNN_kernel_is_an_explicit_approximation(backend):
    assert choose_backend(backend, "bf16") == "onednn"
    check_bf16_approximates_fp32(backend)


def test_bf16_without_native_support_is_refused_naming_the_flag():
    model = RewardEnsemble(OBS, ACT, seed=2)
    obs, actions = data(10)
    with capability.forced(bf16=False):
        for backend in ("auto", "aten", "onednn"):
            with pytest.raises(ValueError, match="avx512_bf16 or amx_bf16"):
                model.predict(obs, actions, precision="bf16", backend=backend)
        with pytest.raises(ValueError, match="avx512_bf16"):
            model.as_reward_fn(precision="bf16")
        assert model.predict(obs, actions).shape == (10,)  # float32 still runs


def test_auto_backend_follows_the_detector():
    model = RewardEnsemble(OBS, ACT, seed=1)
    obs, actions = data(30)
    ref = reference(model, obs, actions).mean(0)
    with capability.forced(onednn=False, bf16=False):
        assert choose_backend("auto", "fp32") == "aten"
        np.testing.assert_allclose(model.predict(obs, actions), ref, rtol=1e-4, atol=1e-5)
        with pytest.raises(ValueError, match="oneDNN"):
            model.predict(obs, actions, backend="onednn")
    with capability.forced(onednn=True):
        assert choose_backend("auto", "fp32") == "onednn"
    with capability.forced(onednn=True, bf16=True):
        assert choose_backend("auto", "bf16") == "onednn"
        assert choose_backend("aten", "bf16") == "aten"


def test_relabels_a_buffer_and_is_seeded():
    model = RewardEnsemble(OBS, ACT, seed=4)
    assert torch.equal(model.net.weights[0], RewardEnsemble(OBS, ACT, seed=4).net.weights[0])
    assert not torch.equal(model.net.weights[0], RewardEnsemble(OBS, ACT, seed=5).net.weights[0])
    obs, actions = data(300, seed=6)
    buf = ReplayBuffer(300, OBS, ACT, name="EB")
    buf.add(
        obs,
        actions,
        obs,
        terminated=False,
        truncated=False,
        collision=False,
        goal=False,
        min_distance=np.inf,
        source=Source.EXPERT,
        episode=0,
        step=np.arange(300),
    )
    buf.relabel(model.as_reward_fn(), batch_size=128)
    np.testing.assert_allclose(
        buf.rewards, reference(model, obs, actions).mean(0), rtol=1e-4, atol=1e-5
    )
    assert buf.num_unlabelled == 0


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="members"):
        RewardEnsemble(OBS, ACT, members=0)
    with pytest.raises(ValueError, match="output"):
        RewardEnsemble(OBS, ACT, output="sigmoid")
    model = RewardEnsemble(OBS, ACT)
    obs, actions = data(4)
    with pytest.raises(ValueError, match="obs and actions"):
        model.predict(obs[:, :10], actions)
    with pytest.raises(ValueError, match="backend"):
        model.predict(obs, actions, backend="cuda")
