"""CADRL, SARL and RGL: forward pass and action selection on masked, variable crowds."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from envsim.vector import CrowdVectorEnv
from trainer.baselines.agent import ValuePolicy
from trainer.baselines.networks import NETWORKS, make
from trainer.baselines.observe import human_state

torch.set_num_threads(1)


def _batch(n: int, b: int = 6, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    robot = torch.rand(b, 9, generator=g) * 4 - 2
    robot[:, 4] = 0.3
    robot[:, 7] = 1.0
    humans = torch.rand(b, n, 5, generator=g) * 8 - 4
    humans[..., 4] = 0.3
    mask = torch.rand(b, n, generator=g) < 0.6
    mask[0] = False  # a world where nobody is seen
    if n:
        mask[1] = True  # one where everybody is
    return robot, humans, mask


def _params(net) -> int:
    return sum(p.numel() for p in net.parameters())


def test_architectures_have_the_original_layer_sizes():
    linear = {
        name: [
            (m.in_features, m.out_features)
            for m in make(name).modules()
            if isinstance(m, torch.nn.Linear)
        ]
        for name in NETWORKS
    }
    assert linear["cadrl"] == [(13, 150), (150, 100), (100, 100), (100, 1)]
    assert linear["sarl"] == [
        (13, 150), (150, 100),  # mlp1
        (100, 100), (100, 50),  # mlp2
        (200, 100), (100, 100), (100, 1),  # attention
        (56, 150), (150, 100), (100, 100), (100, 1),  # mlp3
    ]  # fmt: skip
    assert linear["rgl"][-3:] == [(32, 100), (100, 100), (100, 1)]
    rgl = make("rgl")
    assert len(rgl.w) == 2 and tuple(rgl.w_a.shape) == (32, 32)


@pytest.mark.parametrize("name", sorted(NETWORKS))
@pytest.mark.parametrize("n", [0, 1, 5, 10])
def test_forward_on_masked_variable_crowds(name, n):
    torch.manual_seed(0)
    net = make(name)
    robot, humans, mask = _batch(n)
    v = net(robot, humans, mask)
    assert v.shape == (6,) and torch.isfinite(v).all()
    # masked humans do not matter: scramble them and the value stays
    scrambled = humans.clone()
    scrambled[~mask] = torch.randn(int((~mask).sum()), 5) * 100
    torch.testing.assert_close(net(robot, scrambled, mask), v)
    # nor does padding the crowd with extra unseen humans
    pad = torch.cat([humans, torch.randn(6, 3, 5)], 1)
    torch.testing.assert_close(
        net(robot, pad, torch.cat([mask, torch.zeros(6, 3, dtype=torch.bool)], 1)), v
    )
    # and the order of the humans is irrelevant
    perm = torch.randperm(n)
    torch.testing.assert_close(net(robot, humans[:, perm], mask[:, perm]), v, atol=1e-5, rtol=1e-5)
    # seen humans matter
    if n:
        moved = humans.clone()
        moved[1, :, :2] += 0.5  # all of them: CADRL sees only the closest
        assert not torch.allclose(net(robot, moved, mask)[1], v[1])
    v.sum().backward()  # gradients flow through the masking
    assert all(torch.isfinite(p.grad).all() for p in net.parameters() if p.grad is not None)


@pytest.mark.parametrize("name", sorted(NETWORKS))
@pytest.mark.parametrize("humans", [0, 3, 7])
def test_action_selection_is_the_argmax_of_the_lookahead(name, humans):
    torch.manual_seed(1)
    venv = CrowdVectorEnv(3, preset="fapl", humans=humans, seed=5)
    obs, _ = venv.reset()
    policy = ValuePolicy(make(name), venv.config)
    for _ in range(3):
        state = venv.full_state()
        actions, q = policy.action_values(obs, state)
        a = policy(obs, state)
        assert a.shape == (3, 2) and a.dtype == np.float32
        np.testing.assert_array_equal(a, actions[np.arange(3), np.argmax(q, 1)].astype(np.float32))
        assert np.all(np.hypot(a[:, 0], a[:, 1]) <= 1.0 + 1e-6)
        obs, *_ = venv.step(a)
    # the tracker: velocities of humans seen twice are their displacement over dt
    r, h, m = policy.observed(obs)
    assert h.shape == (3, humans, 5) and np.all(h[~m] == 0)


def test_velocity_from_consecutive_positions_only_when_tracked():
    prev = np.array([[[1.0, 1.0, 0, 0], [0, 0, 0, 0]]], dtype=np.float32)
    cur = np.array([[[1.25, 0.75, 0, 0], [3.0, 3.0, 0, 0]]], dtype=np.float32)
    h = human_state(cur, np.array([[1, 1]]), prev, np.array([[1, 0]]), 0.25)
    np.testing.assert_allclose(h[0, 0], [1.25, 0.75, 1.0, -1.0, 0.3])
    np.testing.assert_allclose(h[0, 1], [3.0, 3.0, 0.0, 0.0, 0.3])
    h = human_state(cur, np.array([[0, 1]]), prev, np.array([[1, 1]]), 0.25)
    assert np.all(h[0, 0] == 0)
