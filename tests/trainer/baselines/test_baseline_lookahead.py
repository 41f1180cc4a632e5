"""The batched one-step look-ahead equals stepping a copy of the env with each action."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from envsim.vector import CrowdVectorEnv
from trainer.baselines.lookahead import Lookahead, action_space


def test_action_space_is_crowdnavs():
    a = action_space(1.0)
    assert a.shape == (81, 2)
    assert np.array_equal(a[0], [0.0, 0.0])
    speeds = np.hypot(a[1:, 0], a[1:, 1]).reshape(5, 16)
    np.testing.assert_allclose(speeds[:, 0], (np.exp(np.arange(1, 6) / 5) - 1) / (np.e - 1))
    assert np.allclose(speeds, speeds[:, :1])
    np.testing.assert_allclose(speeds[-1], 1.0)
    assert action_space(np.array([1.0, 0.5])).shape == (2, 81, 2)


@pytest.mark.parametrize("preset, humans", [("fapl", 5), ("fapl", 3), ("crowdnav", 4)])
def test_lookahead_equals_brute_force_resimulation(preset, humans):
    venv = CrowdVectorEnv(2, preset=preset, humans=humans, seed=3)
    obs, _ = venv.reset()
    rng = np.random.default_rng(0)
    look = Lookahead(venv.config)
    checked = 0
    outcomes = set()
    for _ in range(20):
        state = venv.full_state()
        res = look(state)
        # brute force: for each action, a deep copy of the whole vector env stepped once
        for k in range(0, 81, 5):
            twin = copy.deepcopy(venv)
            o2, r2, term, trunc, info = twin.step(res.actions[:, k])
            for b in range(2):
                if venv.autoreset_pending[b]:
                    continue
                assert res.reward[b, k] == r2[b]
                assert (res.outcome[b, k] != 0) == (term[b] or trunc[b])
                assert np.array_equal(res.obs_robot[b, k], o2["robot"][b])
                assert np.array_equal(res.mask[b, k], o2["mask"][b])
                assert np.array_equal(res.obs_humans[b, k], o2["humans"][b])
                outcomes.add(int(res.outcome[b, k]))
                checked += 1
        # drive towards the goal with some noise, so that the episode goes somewhere
        obs, *_ = venv.step(res.actions[np.arange(2), rng.integers(0, 81, 2)])
    assert checked > 500
    assert len(outcomes) >= 1


def test_prediction_mode_equals_the_query_when_fed_the_truth():
    from trainer.baselines.lookahead import Prediction

    venv = CrowdVectorEnv(3, preset="fapl", humans=6, seed=11)
    venv.reset()
    look = Lookahead(venv.config)
    for _ in range(10):
        state = venv.full_state()
        queried = look(state)
        pos, vel, head = look.humans_next(state)
        truth = Prediction(
            position=pos - vel * venv.config.time_step,  # so that one step lands on pos
            velocity=vel,
            heading=head,
            radius=state.humans.radius,
            present=np.ones((3, 6), dtype=bool),
        )
        fed = look(state, humans=truth)
        np.testing.assert_allclose(fed.reward, queried.reward, atol=1e-9)
        assert np.array_equal(fed.outcome, queried.outcome)
        assert np.array_equal(fed.mask, queried.mask)
        np.testing.assert_allclose(fed.obs_humans, queried.obs_humans, atol=1e-5)
        venv.step(queried.actions[:, 0])


def test_without_query_the_policy_ignores_humans_it_does_not_see():
    import torch

    from trainer.baselines.agent import ValuePolicy
    from trainer.baselines.networks import make

    torch.manual_seed(0)
    venv = CrowdVectorEnv(4, preset="fapl", humans=8, seed=2)
    obs, _ = venv.reset()
    policy = ValuePolicy(make("sarl"), venv.config, query_env=False)
    hidden_seen = False
    for _ in range(6):
        state = venv.full_state()
        _, q = policy.action_values(obs, state)
        hidden = ~state.humans.visible
        hidden_seen |= bool(hidden.any())
        state.humans.position[hidden] += 100.0  # move every unseen human far away
        state.humans.radius[hidden] = 0.01
        _, q2 = policy.action_values(obs, state)
        np.testing.assert_array_equal(q, q2)
        obs, *_ = venv.step(policy(obs, venv.full_state()))
    assert hidden_seen
