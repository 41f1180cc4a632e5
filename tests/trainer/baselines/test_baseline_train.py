"""Imitation pre-training lowers the value error on held-out ORCA episodes; a tiny
IL + RL run trains, saves, loads and evaluates end to end; same seed, same network."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from envsim.evaluate import evaluate
from envsim.scenarios import make_config
from trainer.baselines.agent import load
from trainer.baselines.networks import make
from trainer.baselines.train import (
    BaselineConfig,
    Memory,
    collect_il,
    il_train,
    train_baseline,
    value_error,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def demos():
    cfg = BaselineConfig(humans=5, num_envs=8)
    train = collect_il(24, cfg, seed=0)
    held_out = collect_il(8, cfg, seed=500)  # other seeds: other episodes
    return cfg, train, held_out


def test_demonstration_targets_are_discounted_returns(demos):
    cfg, train, _ = demos
    gbar = cfg.gamma**0.25
    ep = train["episode"] == train["episode"][0]
    v = train["value"][ep]
    # V_t = r_t + gbar V_{t+1}: the last step carries the terminal reward (+1 or -0.25)
    assert -0.25 <= v[-1] <= 1.0
    r = v[:-1] - gbar * v[1:]
    assert np.all(r <= 1e-5)  # no reward before the end but danger penalties (<= 0)
    assert len(train["value"]) > 500


@pytest.mark.parametrize("name", ["cadrl", "sarl", "rgl"])
def test_imitation_lowers_held_out_value_error(demos, name):
    cfg, train, held_out = demos
    torch.manual_seed(0)
    net = make(name)
    before = value_error(net, held_out)
    memory = Memory(10_000, cfg.humans)
    memory.push(train["robot"], train["humans"], train["mask"], train["value"])
    il_train(net, memory, BaselineConfig(model=name, il_epochs=8), np.random.default_rng(0))
    after = value_error(net, held_out)
    baseline = float(np.var(held_out["value"]))  # predicting the mean
    assert after < 0.5 * before
    assert after < baseline


def test_learning_curve_windows():
    from trainer.baselines.train import learning_curve

    eps = [("success", 10, 1)] * 3 + [("collision", 5, 5)] * 2 + [("timeout", 20, 0)]
    c = learning_curve(eps, window=4)
    assert [w["episode"] for w in c] == [4, 6] and [w["episodes"] for w in c] == [4, 2]
    assert c[0]["success_rate"] == 0.75 and c[0]["discomfort_frequency"] == 8 / 35
    assert c[1]["success_rate"] == 0.0 and c[1]["discomfort_frequency"] == 5 / 25


def test_tiny_train_save_load_eval_end_to_end(tmp_path):
    cfg = BaselineConfig(
        model="sarl",
        humans=5,
        il_episodes=16,
        il_epochs=4,
        rl_episodes=6,
        train_batches=4,
        target_update_interval=2,
        num_envs=4,
    )
    net, summary = train_baseline(cfg, tmp_path)
    assert len(summary["rl_outcomes"]) == 6
    pairs = zip(summary["rl_discomfort_steps"], summary["rl_steps"], strict=True)
    assert all(0 <= d <= n for d, n in pairs)
    (curve,) = summary["learning_curve"]  # one (short) window
    assert curve["episodes"] == 6
    assert curve["success_rate"] == summary["rl_outcomes"].count("success") / 6
    disc = sum(summary["rl_discomfort_steps"]) / sum(summary["rl_steps"])
    assert curve["discomfort_frequency"] == disc
    assert summary["il_losses"][-1] < summary["il_losses"][0]
    path = tmp_path / "sarl.pt"
    policy = load(path, make_config("fapl", humans=5))
    report = evaluate("fapl", policy, 5, 8, num_envs=8)
    m = report.metrics
    assert m["episodes"] == 8
    assert abs(m["success_rate"] + m["collision_rate"] + m["timeout_rate"] - 1) < 1e-9
    # the same seed gives the same network, bit for bit
    again, _ = train_baseline(cfg)
    for a, b in zip(net.state_dict().values(), again.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_evaluation_does_not_depend_on_how_many_worlds_run_together():
    torch.manual_seed(3)
    net = make("rgl")
    from trainer.baselines.agent import ValuePolicy

    cfg = make_config("fapl", humans=4)
    runs = [
        evaluate("fapl", ValuePolicy(net, cfg), 4, 6, num_envs=k).to_json()["episodes"]
        for k in (6, 4)
    ]
    assert runs[0] == runs[1]
