"""SAC: the loss terms against a hand computation, a bandit it must solve, config checks,
determinism and resume."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from trainer import capability
from trainer.buffers import ReplayBatch
from trainer.obs import ObsSpec
from trainer.sac import METRIC_KEYS, SAC, SACConfig, squashed_sample


def random_batch(spec: ObsSpec, n: int, seed: int, v_max: float = 1.0) -> ReplayBatch:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, spec.dim, generator=g)
    next_obs = torch.randn(n, spec.dim, generator=g)
    for o in (obs, next_obs):
        o[:, 2] = v_max
        o[:, spec.mask_slice] = (torch.rand(n, spec.num_humans, generator=g) < 0.5).float()
    terminated = torch.zeros(n)
    terminated[::3] = 1.0
    truncated = torch.zeros(n)
    truncated[1::3] = 1.0  # time-outs: must still bootstrap
    return ReplayBatch(
        obs,
        torch.rand(n, 2, generator=g) * 2 - 1,
        next_obs,
        torch.randn(n, generator=g),
        terminated,
        truncated,
    )


def manual_q(critic, x: torch.Tensor, j: int) -> torch.Tensor:
    """Critic j evaluated layer by layer with plain matmuls (independent of baddbmm)."""
    h = x
    n_layers = len(critic.weights)
    for i in range(n_layers):
        h = h @ critic.weights[i][j] + critic.biases[i][j, 0]
        if i < n_layers - 1:
            h = torch.relu(h)
    return h[:, 0]


def manual_sample(actor, features, noise, v_max):
    """tanh-Gaussian via torch.distributions (an independent log-density)."""
    mean, log_std = actor(features)
    base = torch.distributions.Normal(mean, log_std.exp())
    u = mean + log_std.exp() * noise
    a = torch.tanh(u) * v_max
    logp = (base.log_prob(u) - torch.log(1 - torch.tanh(u) ** 2) - math.log(v_max)).sum(1)
    return a, logp


@pytest.mark.parametrize("encoder", ["flat", "attention"])
def test_losses_match_a_hand_computation(encoder):
    spec = ObsSpec(3)
    cfg = SACConfig(encoder=encoder, hidden_sizes=(32, 32), gamma=0.9, init_alpha=0.3)
    sac = SAC(spec, 2, cfg, seed=1)
    # Make online and target critics differ so a swap would be caught.
    with torch.no_grad():
        for p in sac.target_critic.parameters():
            p.add_(0.05)
    batch = random_batch(spec, 12, seed=2, v_max=1.5)
    noise = torch.randn(2, 12, 2, generator=torch.Generator().manual_seed(3))
    out = sac.losses(batch, noise)
    with torch.no_grad():
        alpha = 0.3
        a_next, logp_next = manual_sample(sac.actor, sac.encoder(batch.next_obs), noise[0], 1.5)
        xt = torch.cat([sac.target_encoder(batch.next_obs), a_next], 1)
        q_next = torch.minimum(
            manual_q(sac.target_critic, xt, 0), manual_q(sac.target_critic, xt, 1)
        )
        y = batch.rewards + 0.9 * (1 - batch.terminations) * (q_next - alpha * logp_next)
        x = torch.cat([sac.encoder(batch.obs), batch.actions], 1)
        q1, q2 = manual_q(sac.critic, x, 0), manual_q(sac.critic, x, 1)
        qf = 0.5 * ((q1 - y) ** 2).mean() + 0.5 * ((q2 - y) ** 2).mean()
        feats = sac.encoder(batch.obs)
        a_pi, logp = manual_sample(sac.actor, feats, noise[1], 1.5)
        xp = torch.cat([feats, a_pi], 1)
        q_pi = torch.minimum(manual_q(sac.critic, xp, 0), manual_q(sac.critic, xp, 1))
        actor = (alpha * logp - q_pi).mean()
        alpha_loss = -(math.log(0.3) * (logp + -2.0)).mean()
    torch.testing.assert_close(out.target, y, rtol=1e-5, atol=1e-5)
    # Terminal rows have y = r exactly; truncated rows bootstrap.
    term = batch.terminations == 1
    torch.testing.assert_close(out.target[term], batch.rewards[term])
    assert not torch.allclose(
        out.target[batch.truncations == 1], batch.rewards[batch.truncations == 1]
    )
    torch.testing.assert_close(out.qf_loss, qf, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out.actor_loss, actor, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out.alpha_loss, alpha_loss, rtol=1e-5, atol=1e-6)


def test_squashed_log_prob_matches_torch_distributions():
    g = torch.Generator().manual_seed(0)
    mean, log_std = torch.randn(64, 2, generator=g) * 2, torch.randn(64, 2, generator=g) - 1
    noise = torch.randn(64, 2, generator=g)
    v_max = torch.full((64,), 0.7)
    a, logp = squashed_sample(mean, log_std, noise, v_max)
    # The reference inverts tanh, which float32 cannot do near saturation: use float64.
    m64, s64 = mean.double(), log_std.double().exp()
    a64 = torch.tanh(m64 + s64 * noise.double()) * 0.7
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(m64, s64),
        [torch.distributions.TanhTransform(), torch.distributions.AffineTransform(0.0, 0.7)],
    )
    torch.testing.assert_close(a.double(), a64, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(logp.double(), dist.log_prob(a64).sum(1), rtol=1e-5, atol=1e-4)
    assert (a.abs() <= 0.7).all()


def test_gradients_go_where_the_module_docstring_says():
    """L_pi moves only the actor; L_Q moves the encoder and critics; L_alpha only log_alpha."""
    spec = ObsSpec(3)
    sac = SAC(spec, 2, SACConfig(encoder="attention", hidden_sizes=(16,)), seed=0)
    out = sac.losses(random_batch(spec, 8, seed=1))
    enc, critic, actor = (list(m.parameters()) for m in (sac.encoder, sac.critic, sac.actor))
    grads = torch.autograd.grad(out.actor_loss, enc + critic + actor, allow_unused=True)
    assert all(g is None for g in grads[: len(enc) + len(critic)])
    assert all(g is not None for g in grads[len(enc) + len(critic) :])
    grads = torch.autograd.grad(out.qf_loss, enc + critic + actor, allow_unused=True)
    assert all(g is not None for g in grads[: len(enc) + len(critic)])
    assert all(g is None for g in grads[len(enc) + len(critic) :])
    (g_alpha,) = torch.autograd.grad(out.alpha_loss, [sac.log_alpha])
    assert torch.isfinite(g_alpha)


def test_polyak_update_of_the_targets():
    spec = ObsSpec(2)
    sac = SAC(spec, 2, SACConfig(encoder="attention", hidden_sizes=(16,), tau=0.1), seed=0)
    before = [p.detach().clone() for p in sac._target]
    sac.update(random_batch(spec, 16, seed=0))
    for old, tgt, online in zip(before, sac._target, sac._online, strict=True):
        torch.testing.assert_close(tgt, 0.9 * old + 0.1 * online)


@pytest.fixture
def native_bf16():
    """bfloat16 allowed whatever this CPU (emulated where it lacks avx512_bf16: slower, same math)."""
    with capability.forced(bf16=True):
        yield


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_one_step_bandit_q_converges_to_the_reward_and_the_policy_to_its_peak(
    precision, native_bf16
):
    """A single terminal step with r(a) = 1 - |a - a*|^2: Q(s, a) -> r(a), pi -> a*."""
    spec = ObsSpec(0)
    cfg = SACConfig(
        matmul_precision=precision,
        encoder="flat",
        hidden_sizes=(64, 64),
        actor_lr=1e-3,
        critic_lr=1e-3,
        autotune=False,
        init_alpha=1e-3,
    )
    sac = SAC(spec, 2, cfg, seed=0)
    best = torch.tensor([0.5, -0.3])
    obs = torch.zeros(256, spec.dim)
    obs[:, 2] = 1.0  # v_max

    def reward(a: torch.Tensor) -> torch.Tensor:
        return 1.0 - (a - best).square().sum(1)

    g = torch.Generator().manual_seed(1)
    for _ in range(1000):
        a = torch.rand(256, 2, generator=g) * 2 - 1
        sac.update(
            ReplayBatch(obs, a, obs, reward(a), torch.ones(256), torch.zeros(256)),
            return_metrics=False,
        )
    grid = torch.stack(
        torch.meshgrid(torch.linspace(-0.9, 0.9, 7), torch.linspace(-0.9, 0.9, 7), indexing="ij"),
        -1,
    ).reshape(-1, 2)
    with torch.no_grad():
        q = sac.critic(torch.cat([obs[: len(grid)], grid], 1))
    assert (q - reward(grid)).abs().max() < 0.06  # r spans [-2.3, 1] on the grid
    action = sac.act(obs[0].numpy(), deterministic=True)
    np.testing.assert_allclose(action, best.numpy(), atol=0.1)  # a random policy: ~0.6


def test_update_returns_the_documented_metrics_and_learns_alpha():
    spec = ObsSpec(2)
    sac = SAC(spec, 2, SACConfig(hidden_sizes=(16,)), seed=0)
    m = sac.update(random_batch(spec, 32, seed=0))
    assert tuple(m) == METRIC_KEYS and all(
        isinstance(v, float) and math.isfinite(v) for v in m.values()
    )
    assert m["losses/alpha"] == pytest.approx(0.1)
    assert sac.alpha != pytest.approx(0.1, abs=0, rel=1e-9)  # the temperature moved
    assert sac.update(random_batch(spec, 32, seed=1), return_metrics=False) == {}
    assert sac.num_updates == 2


def params(sac: SAC) -> list[torch.Tensor]:
    mods = (sac.encoder, sac.critic, sac.actor, sac.target_encoder, sac.target_critic)
    return [p.detach().clone() for m in mods for p in m.parameters()] + [
        sac.log_alpha.detach().clone()
    ]


def test_same_seed_same_results_bit_for_bit_and_resume():
    spec = ObsSpec(3)
    cfg = SACConfig(hidden_sizes=(32, 32))
    batches = [random_batch(spec, 32, seed=s) for s in range(8)]
    a, b = SAC(spec, 2, cfg, seed=7), SAC(spec, 2, cfg, seed=7)
    for batch in batches[:4]:
        assert a.update(batch) == b.update(batch)
    assert all(torch.equal(x, y) for x, y in zip(params(a), params(b), strict=True))
    saved = a.state_dict()
    for batch in batches[4:]:
        a.update(batch)
    act_a = a.act(batches[0].obs.numpy())
    resumed = SAC(spec, 2, cfg, seed=123)  # different seed: everything comes from the state
    resumed.load_state_dict(saved)
    for batch in batches[4:]:
        resumed.update(batch)
    assert all(torch.equal(x, y) for x, y in zip(params(a), params(resumed), strict=True))
    np.testing.assert_array_equal(resumed.act(batches[0].obs.numpy()), act_a)
    assert resumed.num_updates == 8
    other = SAC(spec, 2, cfg, seed=8)
    assert not all(
        torch.equal(x, y)
        for x, y in zip(params(SAC(spec, 2, cfg, seed=7)), params(other), strict=True)
    )
    with pytest.raises(ValueError, match="config"):
        SAC(spec, 2, SACConfig(hidden_sizes=(16,)), seed=7).load_state_dict(saved)


def test_act_shapes_bounds_and_dict_observations():
    spec = ObsSpec(2)
    sac = SAC(spec, 2, SACConfig(hidden_sizes=(16,)), seed=0)
    obs = random_batch(spec, 10, seed=0, v_max=0.5).obs.numpy()
    acts = sac.act(obs)
    assert acts.shape == (10, 2) and acts.dtype == np.float32 and (np.abs(acts) <= 0.5).all()
    single = sac.act(obs[0], deterministic=True)
    assert single.shape == (2,)
    np.testing.assert_array_equal(single, sac.act(obs[0], deterministic=True))
    as_dict = spec.unflatten(obs)
    np.testing.assert_allclose(
        sac.act(as_dict, deterministic=True), sac.act(obs, deterministic=True)
    )
    before = torch.random.get_rng_state()
    sac.act(obs)
    assert torch.equal(before, torch.random.get_rng_state())  # no global RNG use
    with pytest.raises(ValueError, match="shape"):
        sac.act(obs[:, :-1])
    with pytest.raises(ValueError, match="NaN"):
        sac.act(np.full_like(obs, np.nan))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("gamma", 1.0),
        ("gamma", -0.1),
        ("tau", 0.0),
        ("actor_lr", -1e-3),
        ("critic_lr", 0),
        ("alpha_lr", float("nan")),
        ("init_alpha", 0.0),
        ("hidden_sizes", ()),
        ("hidden_sizes", (256, -1)),
        ("encoder", "transformer"),
        ("encoder_embed_dim", 0),
        ("encoder_human_hidden", -3),
        ("target_entropy", float("inf")),
        ("log_std_min", 3.0),
        ("autotune", "yes"),
        ("matmul_precision", "float16"),
    ],
)
def test_bad_config_values_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"SACConfig.{field}"):
        SACConfig(**{field: value})


def test_from_dict_rejects_unknown_fields_and_constructor_checks():
    assert SACConfig.from_dict({"hidden_sizes": [8, 8]}).hidden_sizes == (8, 8)
    with pytest.raises(ValueError, match="unknown field.*batch"):
        SACConfig.from_dict({"batch": 3})
    with pytest.raises(ValueError, match="action_dim"):
        SAC(ObsSpec(1), 0)
    with pytest.raises(ValueError, match="seed"):
        SAC(ObsSpec(1), 2, seed=-1)


def test_bfloat16_without_native_support_is_refused_naming_the_flag():
    with capability.forced(bf16=False):
        cfg = SACConfig(matmul_precision="bfloat16")  # a config may travel to another machine
        with pytest.raises(ValueError, match="matmul_precision.*avx512_bf16 or amx_bf16"):
            SAC(ObsSpec(2), 2, cfg, seed=0)
        SAC(ObsSpec(2), 2, SACConfig(), seed=0)  # float32 runs everywhere


@pytest.mark.parametrize("encoder", ["flat", "attention"])
def test_bfloat16_matmuls_approximate_the_float32_losses(encoder, native_bf16):
    spec = ObsSpec(3)
    batch = random_batch(spec, 64, seed=4)
    noise = torch.randn(2, 64, 2, generator=torch.Generator().manual_seed(5))
    exact = SAC(spec, 2, SACConfig(encoder=encoder), seed=2).losses(batch, noise)
    approx = SAC(spec, 2, SACConfig(encoder=encoder, matmul_precision="bfloat16"), seed=2).losses(
        batch, noise
    )
    for name in ("target", "q_values", "log_prob", "qf_loss", "actor_loss"):
        a, b = getattr(approx, name), getattr(exact, name)
        assert a.dtype == torch.float32
        torch.testing.assert_close(a, b, rtol=0.05, atol=0.05, msg=name)
    assert not torch.equal(approx.q_values, exact.q_values)  # it really ran in bfloat16
