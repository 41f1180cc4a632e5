"""RGL's model-predictive variant: the state predictor on masked crowds and on held-out
ORCA transitions, the tree search against the one-step look-ahead (depth 1) and against a
brute-force recursion (depth 2, 3), seeded training, `fapl baseline rgl-mp` + `fapl eval`."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from envsim.vector import CrowdVectorEnv
from fapl.cli import main
from trainer.baselines.agent import ValuePolicy
from trainer.baselines.lookahead import Prediction, action_space
from trainer.baselines.networks import RGL, StatePredictor, make
from trainer.baselines.observe import HUMAN_RADIUS, human_state, robot_state
from trainer.baselines.planning import PlanningPolicy
from trainer.baselines.train import (
    BaselineConfig,
    Memory,
    collect_il,
    il_train,
    predictor_error,
    train_baseline,
)

torch.set_num_threads(1)


def _nets(seed: int = 0) -> tuple[torch.nn.Module, torch.nn.Module]:
    torch.manual_seed(seed)
    return make("rgl-mp"), StatePredictor()


def _worlds(humans: int, b: int = 2, seed: int = 5, steps: int = 2):
    """A vector env a few steps into its episodes (so some humans are tracked)."""
    venv = CrowdVectorEnv(b, preset="fapl", humans=humans, seed=seed)
    obs, _ = venv.reset()
    for _ in range(steps):
        obs, *_ = venv.step(np.tile([[0.4, 0.0]], (b, 1)).astype(np.float32))
    return venv, obs


@pytest.mark.parametrize("n", [0, 1, 5, 10])
def test_predictor_forward_on_masked_variable_crowds(n):
    torch.manual_seed(0)
    p = StatePredictor()
    b = 6
    robot = torch.rand(b, 9) * 4 - 2
    robot[:, 4], robot[:, 7] = 0.3, 1.0
    humans = torch.rand(b, n, 5) * 8 - 4
    humans[..., 4] = 0.3
    mask = torch.rand(b, n) < 0.6
    mask[0] = False
    if n:
        mask[1] = True
    v = p(robot, humans, mask)
    assert v.shape == (b, n, 2) and torch.isfinite(v).all()
    assert torch.all(v[~mask] == 0)  # nothing predicted for the unseen
    scrambled = humans.clone()
    scrambled[~mask] = torch.randn(int((~mask).sum()), 5) * 100
    torch.testing.assert_close(p(robot, scrambled, mask), v)
    pad = torch.cat([humans, torch.randn(b, 3, 5)], 1)
    padded = p(robot, pad, torch.cat([mask, torch.zeros(b, 3, dtype=torch.bool)], 1))
    torch.testing.assert_close(padded[:, :n], v)
    # rotating the whole scene about the robot rotates the prediction (the rotated frame)
    if n:
        moved = humans.clone()
        moved[1, :, 2:4] += 0.5
        assert not torch.allclose(p(robot, moved, mask)[1], v[1])
    v.sum().backward()
    assert all(torch.isfinite(q.grad).all() for q in p.parameters() if q.grad is not None)


@pytest.mark.parametrize("humans", [0, 1, 5, 10])
def test_planning_selects_among_the_expanded_actions(humans):
    venv, obs = _worlds(humans)
    net, pred = _nets()
    policy = PlanningPolicy(net, pred, venv.config, depth=2, width=2)
    for _ in range(2):
        state = venv.full_state()
        actions, q = policy.action_values(obs, state)
        assert q.shape == (2, 81)
        assert np.all(np.isfinite(q).sum(1) == 2)  # the w = 2 expanded actions
        a = policy(obs, state)
        np.testing.assert_array_equal(a, actions[np.arange(2), np.argmax(q, 1)].astype(np.float32))
        obs, *_ = venv.step(a)
    venv.close()


@pytest.fixture(scope="module")
def transitions():
    cfg = BaselineConfig(model="rgl-mp", humans=5, num_envs=8, il_epochs=8)
    return cfg, collect_il(24, cfg, seed=0), collect_il(8, cfg, seed=500)


def test_transitions_are_the_next_observed_velocities(transitions):
    _, train, _ = transitions
    ep = train["episode"] == train["episode"][0]
    h, m = train["humans"][ep], train["mask"][ep]
    nv, nm = train["next_velocity"][ep], train["next_mask"][ep]
    np.testing.assert_array_equal(nm[:-1], m[:-1] & m[1:])
    assert not nm[-1].any()
    # seen at t and t + 1: the next velocity is the displacement over dt
    disp = (h[1:, :, :2] - h[:-1, :, :2]) / 0.25
    np.testing.assert_allclose(nv[:-1][nm[:-1]], disp[nm[:-1]], atol=1e-4)
    assert nm.any() and train["next_mask"].sum() > 1000


def test_predictor_loss_falls_on_held_out_orca_transitions(transitions):
    cfg, train, held_out = transitions
    net, pred = _nets()
    before = predictor_error(pred, held_out)
    memory = Memory(10_000, cfg.humans)
    keys = ("robot", "humans", "mask", "value", "next_velocity", "next_mask")
    memory.push(*(train[k] for k in keys))
    losses: list[float] = []
    il_train(net, memory, cfg, np.random.default_rng(0), pred, losses)
    after = predictor_error(pred, held_out)
    assert len(losses) == cfg.il_epochs and losses[-1] < losses[0]
    assert after < 0.5 * before
    # as good as constant velocity (ORCA humans mostly keep their velocity) or better
    assert after < 1.05 * predictor_error(None, held_out)


@settings(max_examples=8, deadline=None)
@given(humans=st.integers(0, 6), seed=st.integers(0, 1000), steps=st.integers(0, 3))
def test_depth_one_with_constant_velocity_is_the_one_step_lookahead(humans, seed, steps):
    venv, obs = _worlds(humans, seed=seed, steps=steps)
    net, _ = _nets(seed)
    state = venv.full_state()
    one = ValuePolicy(net, venv.config, query_env=False)
    plan = PlanningPolicy(net, None, venv.config, depth=1, width=2)
    for p in (one, plan):  # the same tracks: the observation before this one
        p.observed(obs)
    a1, q1 = one.action_values(obs, state)
    a2, q2 = plan.action_values(obs, state)
    venv.close()
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(q1, q2)


def test_depth_one_with_the_predictor_is_the_lookahead_on_its_prediction():
    venv, obs = _worlds(5, steps=3)
    net, pred = _nets(2)
    plan = PlanningPolicy(net, pred, venv.config, depth=1, width=2)
    state = venv.full_state()
    _, q = plan.action_values(obs, state)
    # by hand: ValuePolicy's one-step look-ahead, the predictor's velocities in place of
    # the constant ones
    one = ValuePolicy(net, venv.config, query_env=False)
    rs, hs, seen = one.observed(obs)
    with torch.no_grad():
        v_next = pred(torch.from_numpy(rs), torch.from_numpy(hs), torch.from_numpy(seen)).numpy()
    h = obs["humans"].astype(np.float64)
    look = one.lookahead(
        state,
        humans=Prediction(
            h[..., :2],
            v_next.astype(np.float64),
            np.arctan2(h[..., 3], h[..., 2]),
            np.full(seen.shape, HUMAN_RADIUS),
            seen,
        ),
    )
    b, k = look.reward.shape
    nh = human_state(look.obs_humans, look.mask, obs["humans"][:, None], obs["mask"][:, None], 0.25)
    v = one.values(
        robot_state(look.obs_robot).reshape(b * k, -1),
        nh.reshape(b * k, 5, 5),
        (look.mask != 0).reshape(b * k, 5),
    ).reshape(b, k)
    g = 0.9 ** (0.25 * state.robot.v_pref)
    np.testing.assert_allclose(q, look.reward + g[:, None] * v * ~look.done, rtol=0, atol=1e-6)
    # and the learned velocities are not the constant ones: the search used the predictor
    assert not np.allclose(v_next[seen], hs[seen][:, 2:4])
    venv.close()


def _children(policy: PlanningPolicy, node: dict) -> list[tuple]:
    """Every action from one node, one at a time: (score, reward, done, V, child)."""
    g = policy.gamma ** (policy.dt * node["v_pref"])
    known = node["known"]
    hum = np.zeros((1, len(known), 5), np.float32)
    hum[0, :, :2], hum[0, :, 2:4], hum[0, :, 4] = node["hp"], node["hv"], HUMAN_RADIUS
    hum[0, ~known] = 0
    with torch.no_grad():
        vel = (
            policy.predictor(
                torch.from_numpy(robot_state(node["obs_r"][None])),
                torch.from_numpy(hum),
                torch.from_numpy(known[None]),
            )[0]
            .numpy()
            .astype(np.float64)
        )
    robot = tuple(np.array([node[k]]) for k in ("p", "goal", "r", "v_pref", "v_min", "t"))
    out = []
    for a in action_space(node["v_pref"]):
        look = policy.lookahead.predicted(
            a[None, None],
            robot,
            Prediction(
                node["hp"][None],
                vel[None],
                np.zeros((1, len(known))),
                np.full((1, len(known)), HUMAN_RADIUS),
                known[None],
            ),
        )
        seen = look.mask[0, 0] != 0
        hs = human_state(look.obs_humans[0], look.mask[0], node["obs_h"], node["seen"], 0.25)
        v = float(policy.values(robot_state(look.obs_robot[0]), hs, seen[None])[0])
        done = bool(look.done[0, 0])
        r = float(look.reward[0, 0])
        child = dict(
            node,
            p=node["p"] + a * 0.25,
            t=node["t"] + 0.25,
            obs_r=look.obs_robot[0, 0],
            hp=node["hp"] + vel * 0.25,
            hv=vel,
            obs_h=look.obs_humans[0, 0],
            seen=seen,
        )
        out.append((r + g * v * (not done), r, done, v, child))
    return out


def _best(children: list[tuple], width: int) -> list[int]:
    return sorted(range(len(children)), key=lambda i: -children[i][0])[:width]


def _brute_value(policy, node: dict, depth: int, width: int, value: float) -> float:
    """RGL's V_planning(s, depth), recursively, one node at a time."""
    if depth == 1:
        return value
    g = policy.gamma ** (policy.dt * node["v_pref"])
    ch = _children(policy, node)
    best = max(
        ch[i][1] + g * _brute_value(policy, ch[i][4], depth - 1, width, ch[i][3]) * (not ch[i][2])
        for i in _best(ch, width)
    )
    return value / depth + (depth - 1) / depth * best


def _root(obs, state, b: int) -> dict:
    h = obs["humans"][b].astype(np.float64)
    r = state.robot
    seen = obs["mask"][b] != 0
    return {
        "p": r.position[b],
        "goal": r.goal[b],
        "r": r.radius[b],
        "v_pref": r.v_pref[b],
        "v_min": r.v_min[b],
        "t": state.time[b],
        "obs_r": obs["robot"][b],
        "known": seen,
        "seen": seen,
        "obs_h": obs["humans"][b],
    } | {"hp": h[:, :2]}


class _SeenPositions(torch.nn.Module):
    """A value that every seen human's position moves (an untrained RGL may prefer
    branches where nobody is seen, where the humans' predicted positions never matter)."""

    def forward(self, robot, humans, mask):
        return 0.1 * (humans[..., 0] * mask).sum(1) + 0.01 * robot[:, 0]


@pytest.mark.parametrize("value", ["rgl", "positions"])
@pytest.mark.parametrize(("depth", "width", "worlds"), [(2, 2, 2), (2, 3, 1), (3, 2, 1)])
def test_tree_search_equals_a_brute_force_recursion(depth, width, worlds, value):
    venv = CrowdVectorEnv(worlds, preset="fapl", humans=8, seed=5)
    obs, _ = venv.reset()
    net, pred = _nets(4)
    if value == "positions":
        net = _SeenPositions()
    policy = PlanningPolicy(net, pred, venv.config, depth=depth, width=width)
    for _ in range(3):  # the policy sees each observation, so it tracks the humans
        policy(obs, venv.full_state())
        obs, *_ = venv.step(np.tile([[0.4, 0.0]], (worlds, 1)).astype(np.float32))
    state = venv.full_state()
    _, hs, seen = policy.observed(obs)
    assert (np.abs(hs[0, :, 2:4]).sum(-1) > 0).sum() == 4  # 4 tracked humans in world 0
    _, q = policy.action_values(obs, state)
    for b in range(worlds):
        node = _root(obs, state, b) | {"hv": hs[b, :, 2:4].astype(np.float64)}
        g = policy.gamma ** (policy.dt * node["v_pref"])
        ch = _children(policy, node)
        want = np.full(81, -np.inf)
        for i in _best(ch, width):
            sub = _brute_value(policy, ch[i][4], depth, width, ch[i][3])
            want[i] = ch[i][1] + g * sub * (not ch[i][2])
        np.testing.assert_allclose(q[b], want, rtol=0, atol=1e-5)
    venv.close()


def test_config_defaults_and_checks():
    cfg = BaselineConfig(model="rgl-mp", preset="crowdnav")
    assert (cfg.planning_depth, cfg.planning_width, cfg.query_env) == (2, 2, False)
    assert (BaselineConfig(model="rgl").planning_depth, BaselineConfig().planning_width) == (1, 1)
    for bad in (
        {"model": "sarl", "planning_depth": 2},
        {"model": "rgl-mp", "query_env": True},
        {"model": "rgl-mp", "planning_width": 0},
        {"model": "rgl-mp", "planning_width": 82},
    ):
        with pytest.raises(ValueError):
            BaselineConfig(**bad)


def test_same_seed_same_planner_and_cli_train_then_eval(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["baseline", "rgl-mp", "--out", str(out), "--humans", "3", "--il-episodes", "4"]
    argv += ["--il-epochs", "2", "--rl-episodes", "2", "--train-batches", "2", "--num-envs", "2"]
    assert main(argv) == 0
    saved = torch.load(out / "rgl-mp.pt", weights_only=False)
    assert saved["model"] == "rgl-mp" and saved["planning"] == [2, 2]
    assert saved["query_env"] is False
    summary = json.loads((out / "rgl-mp-summary.json").read_text())
    assert len(summary["rl_outcomes"]) == 2 and len(summary["il_predictor_losses"]) == 2
    # the same config trains the same value network and predictor, bit for bit
    cfg = BaselineConfig(
        model="rgl-mp", humans=3, il_episodes=4, il_epochs=2, rl_episodes=2, train_batches=2,
        num_envs=2,
    )  # fmt: skip
    net, _ = train_baseline(cfg, tmp_path / "again")
    again = torch.load(tmp_path / "again" / "rgl-mp.pt", weights_only=False)
    for key in ("state_dict", "predictor_state_dict"):
        for a, b in zip(saved[key].values(), again[key].values(), strict=True):
            assert torch.equal(a, b)
    assert isinstance(net, RGL)
    reports = []
    for i in range(2):
        path = tmp_path / f"eval{i}.json"
        rc = main(["eval", "--policy", str(out / "rgl-mp.pt"), "--humans", "4", "--episodes", "2"]
                  + ["--json", str(path), "--no-progress"])  # fmt: skip
        assert rc == 0
        reports.append(json.loads(path.read_text()))
    assert reports[0]["settings"]["policy"] == "PlanningPolicy"
    assert reports[0]["metrics"]["episodes"] == 2
    assert reports[0]["episodes"] == reports[1]["episodes"]  # deterministic
