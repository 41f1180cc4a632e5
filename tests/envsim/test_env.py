"""CrowdEnv: the gymnasium contract, determinism, the spec's rules, bad input."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import envsim
from envsim import scenarios
from envsim.env import CrowdEnv, observation
from envsim.policies import OrcaRobotPolicy
from envsim.record import StepRecord
from envsim.scenarios import CrowdNavConfig, FaplConfig, make_config

PRESETS = tuple(scenarios.PRESETS)


def goal_action(env: CrowdEnv) -> np.ndarray:
    s = env.full_state()
    d = s.robot.goal - s.robot.position
    n = float(np.hypot(*d))
    return (d / n if n > 1 else d).astype(np.float32)


def rollout(env: CrowdEnv, seed: int, steps: int, action_seed: int = 0):
    """(obs, reward, terminated, truncated, info) of every step, resetting on episode end."""
    rng = np.random.default_rng(action_seed)
    out = [env.reset(seed=seed)]
    for _ in range(steps):
        res = env.step(rng.uniform(-1.5, 1.5, 2).astype(np.float32))
        out.append(res)
        if res[2] or res[3]:
            out.append(env.reset())
    return out


def assert_same(a, b):
    """Bit-for-bit equality of nested obs dicts / scalars / info dicts."""
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_same(a[k], b[k])
    elif isinstance(a, tuple | list):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_same(x, y)
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape
        assert a.tobytes() == b.tobytes()
    else:
        assert type(a) is type(b) and (a == b or (a != a and b != b)), (a, b)


# ----------------------------------------------------------------------------- gymnasium


@pytest.mark.parametrize("preset", PRESETS)
def test_check_env_passes(preset):
    env = gym.make("envsim/CrowdNav-v0", preset=preset, humans=5)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    # Positions are unbounded by design; anything else gymnasium complains about is a bug.
    other = [str(w.message) for w in caught if "infinity" not in str(w.message)]
    assert not other, other


def test_registration_is_import_light():
    code = (
        "import sys, envsim, gymnasium; "
        "assert 'numba' not in sys.modules, 'numba imported'; "
        "assert 'envsim.env' not in sys.modules; "
        "assert envsim.ENV_ID in gymnasium.registry"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_make_builds_the_preset():
    env = gym.make(envsim.ENV_ID, preset="crowdnav", humans=10)
    assert isinstance(env.unwrapped, CrowdEnv)
    assert isinstance(env.unwrapped.config, CrowdNavConfig)
    obs, info = env.reset(seed=0)
    assert obs["humans"].shape == (10, 4) and obs["mask"].shape == (10,)
    assert env.observation_space.contains(obs)


@pytest.mark.parametrize("humans,limit", [(5, 30.0), (10, 35.0), (15, 40.0), (0, 25.0), (7, 32.0)])
def test_fapl_time_limits_follow_the_paper(humans, limit):
    assert make_config("fapl", humans=humans).effective_time_limit == limit
    assert make_config("fapl", humans=humans, time_limit=12.5).effective_time_limit == 12.5


# ------------------------------------------------------------------------- determinism


@pytest.mark.parametrize("preset", PRESETS)
def test_same_seed_same_actions_same_everything(preset):
    a = rollout(CrowdEnv(preset, humans=7), seed=11, steps=300)
    b = rollout(CrowdEnv(preset, humans=7), seed=11, steps=300)
    assert_same(a, b)
    c = rollout(CrowdEnv(preset, humans=7), seed=12, steps=5)
    assert not np.array_equal(a[0][0]["humans"], c[0][0]["humans"])


def test_fapl_test_case_does_not_depend_on_history_nor_consume_the_seeded_stream():
    first = CrowdEnv("fapl", humans=5)
    first.reset(seed=3)
    obs_case, info = first.reset(options={"case": 4})
    assert info["case"] == 4
    run_case = [first.step(goal_action(first)) for _ in range(60)]
    after_case = first.reset()

    other = CrowdEnv("fapl", humans=5)
    other.reset(seed=99)
    for _ in range(10):
        other.step(np.array([0.3, 0.2], dtype=np.float32))
    obs_again, _ = other.reset(options={"case": 4})
    assert_same(obs_case, obs_again)
    assert_same(run_case, [other.step(goal_action(other)) for _ in range(60)])

    plain = CrowdEnv("fapl", humans=5)
    plain.reset(seed=3)
    assert_same(after_case, plain.reset())


# ------------------------------------------------------------------------- observation


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), humans=st.integers(0, 12), preset=st.sampled_from(PRESETS))
def test_observation_matches_the_full_state(seed, humans, preset):
    env = CrowdEnv(preset, humans=humans)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    fov = env.config.fov
    for _ in range(25):
        assert env.observation_space.contains(obs)
        s = env.full_state()
        r = obs["robot"]
        expected_robot = [
            *s.robot.velocity,
            s.robot.v_pref,
            s.robot.v_min,
            *s.robot.position,
            s.robot.radius,
            s.robot.heading,
            *s.robot.goal,
        ]
        assert np.array_equal(r, np.array(expected_robot, dtype=np.float32))
        # Heading: velocity direction, or towards the goal when still.
        v = s.robot.velocity
        if np.hypot(*v) > env.config.still_speed:
            assert s.robot.heading == math.atan2(v[1], v[0])
        else:
            g = s.robot.goal - s.robot.position
            assert s.robot.heading == math.atan2(g[1], g[0])
        # Field of view, computed independently from angles.
        rel = s.humans.position - s.robot.position
        ang = np.arctan2(rel[:, 1], rel[:, 0]) - s.robot.heading
        ang = np.abs((ang + np.pi) % (2 * np.pi) - np.pi)
        clear = np.abs(ang - fov / 2) > 1e-9  # away from the boundary
        if fov < 2 * np.pi:
            assert np.array_equal((ang <= fov / 2)[clear], s.humans.visible[clear])
        else:
            assert s.humans.visible.all()
        assert np.array_equal(obs["mask"], s.humans.visible.astype(np.int8))
        hidden = obs["mask"] == 0
        assert not obs["humans"][hidden].any()
        seen = ~hidden
        beta = s.humans.heading[seen]
        expected = np.stack(
            [*s.humans.position[seen].T, np.cos(beta), np.sin(beta)], axis=-1
        ).astype(np.float32)
        assert np.array_equal(obs["humans"][seen], expected)
        obs, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 2))
        if term or trunc:
            break


def test_fov_is_90_degrees_for_fapl_and_360_for_crowdnav():
    assert CrowdEnv("fapl").config.fov == pytest.approx(math.pi / 2)
    env = CrowdEnv("crowdnav", humans=10)
    obs, _ = env.reset(seed=1)
    assert obs["mask"].all()


# ------------------------------------------------------------------- start states


@pytest.mark.parametrize("humans", [5, 10, 15])
def test_fapl_start_states_follow_the_documented_generator(humans):
    env = CrowdEnv("fapl", humans=humans)
    cfg: FaplConfig = env.config
    x0, x1, y0, y1 = cfg.sample_bounds
    for seed in range(20):
        env.reset(seed=seed)
        s = env.full_state()
        route = np.hypot(*(s.robot.goal - s.robot.position))
        assert 18.0 <= route <= math.hypot(18, 4) + 1e-12
        assert s.robot.position[1] == -9 and s.robot.goal[1] == 9
        r, vp = s.humans.radius, s.humans.v_pref
        assert ((r >= 0.2) & (r <= 0.4)).all() and ((vp >= 0.5) & (vp <= 1.5)).all()
        p, g = s.humans.position, s.humans.goal
        for q in (p, g):
            assert ((q[:, 0] >= x0) & (q[:, 0] <= x1) & (q[:, 1] >= y0) & (q[:, 1] <= y1)).all()
        assert (np.hypot(*(g - p).T) >= cfg.goal_min_dist).all()
        # Nobody starts overlapping: surface gaps >= 0.2 m to the robot's start and goal
        # and between humans.
        for anchor in (s.robot.position, s.robot.goal):
            assert (np.hypot(*(p - anchor).T) - r - s.robot.radius >= 0.2).all()
        gaps = np.hypot(*(p[:, None] - p[None]).transpose(2, 0, 1)) - r[:, None] - r[None]
        assert (gaps[~np.eye(humans, dtype=bool)] >= 0.2).all()
        assert (s.humans.velocity == 0).all() and (s.robot.velocity == 0).all()


def test_fapl_human_parameters_are_gaussian_around_the_documented_means():
    env = CrowdEnv("fapl", humans=15)
    r, v = [], []
    for seed in range(40):
        env.reset(seed=seed)
        s = env.full_state()
        r.append(s.humans.radius)
        v.append(s.humans.v_pref)
    r, v = np.concatenate(r), np.concatenate(v)
    assert abs(r.mean() - 0.3) < 0.005 and abs(r.std() - 0.03) < 0.005
    assert abs(v.mean() - 1.0) < 0.02 and abs(v.std() - 0.1) < 0.015


def test_fapl_humans_take_new_goals_and_keep_moving():
    env = CrowdEnv("fapl", humans=10, time_limit=200.0)
    env.reset(seed=5)
    cfg = env.config
    goals = env.full_state().humans.goal
    changed = np.zeros(10, dtype=bool)
    for _ in range(400):  # 100 s; the robot stands still at its start
        before = env.full_state()
        _, _, term, trunc, _ = env.step(np.zeros(2, dtype=np.float32))
        after = env.full_state()
        new = (after.humans.goal != before.humans.goal).any(axis=1)
        if new.any():
            # A regoal happens when the human arrived (within its radius of its goal) ...
            arrived = np.hypot(*(after.humans.position - before.humans.goal).T)
            assert (arrived[new] < after.humans.radius[new]).all()
            # ... and the new goal is far enough and inside the sampling area.
            far = np.hypot(*(after.humans.goal - after.humans.position).T)
            assert (far[new] >= cfg.goal_min_dist).all()
        changed |= (after.humans.goal != goals).any(axis=1)
        speed = np.hypot(*after.humans.velocity.T)
        # ORCA keeps humans at their max speed (its 3-D fallback may exceed it by ~1e-4).
        assert (speed <= after.humans.v_pref * (1 + 1e-3)).all()
        if term or trunc:
            env.reset(seed=5)
            break
    assert changed.sum() >= 8


@settings(max_examples=15, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**31 - 1), humans=st.integers(2, 15))
def test_fapl_humans_that_start_apart_stay_apart(seed, humans):
    """ORCA humans (with CrowdNav's +0.01 m margin) never overlap each other over 60 s of
    walking and regoaling; the robot is invisible to them and stands aside."""
    env = CrowdEnv("fapl", humans=humans, time_limit=60.0)
    env.reset(seed=seed)
    off_diagonal = ~np.eye(humans, dtype=bool)
    for _ in range(240):
        s = env.full_state()
        p, r = s.humans.position, s.humans.radius
        gaps = np.hypot(*(p[:, None] - p[None]).transpose(2, 0, 1)) - r[:, None] - r[None]
        assert gaps[off_diagonal].min() > 0
        # RVO2's 3-D fallback may exceed the max speed by ~1e-4 (relative), never more.
        assert (np.hypot(*s.humans.velocity.T) <= s.humans.v_pref * (1 + 1e-3)).all()
        _, _, term, trunc, _ = env.step(np.zeros(2, dtype=np.float32))
        if term or trunc:
            break


# ------------------------------------------------------------------- rules per step


def segment_distance(p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Distance from the origin to the segments p0[i]-p1[i] (independent numpy version)."""
    d = p1 - p0
    dd = (d * d).sum(-1)
    u = np.where(dd > 0, -(p0 * d).sum(-1) / np.where(dd > 0, dd, 1), 0.0).clip(0, 1)
    c = p0 + u[:, None] * d
    return np.hypot(c[:, 0], c[:, 1])


@pytest.mark.parametrize("preset", PRESETS)
def test_reward_and_events_follow_the_documented_rules(preset):
    env = CrowdEnv(preset, humans=10)
    cfg = env.config
    dt = cfg.time_step
    policy = OrcaRobotPolicy()
    seen_events = set()
    for seed in range(12):
        env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        while True:
            s0 = env.full_state()
            a = policy(s0) if seed % 2 else rng.uniform(-1, 1, 2).astype(np.float32)
            _, reward, term, trunc, info = env.step(a)
            s1 = env.full_state()
            executed = s1.robot.velocity
            # Closest surface distance along the relative motion of the step.
            rel0 = s0.humans.position - s0.robot.position
            if preset == "crowdnav":
                rel1 = rel0 + (s0.humans.velocity - executed) * dt
            else:
                rel1 = rel0 + (s1.humans.velocity - executed) * dt
            d = float(np.min(segment_distance(rel0, rel1) - s0.humans.radius - s0.robot.radius))
            assert info["min_distance"] == pytest.approx(d, abs=1e-9)
            d = info["min_distance"]
            reached = np.hypot(*(s0.robot.position + executed * dt - s0.robot.goal)) < 0.3
            assert info["discomfort"] == (d < 0.3) and info["danger"] == (d < 0.2)
            if preset == "crowdnav":
                if s0.time >= cfg.time_limit - 1:
                    expected, outcome = 0.0, "timeout"
                elif d < 0:
                    expected, outcome = -0.25, "collision"
                elif reached:
                    expected, outcome = 1.0, "success"
                else:
                    expected = (d - 0.2) * 0.5 * dt if d < 0.2 else 0.0
                    outcome = None
            else:
                if d < 0:
                    expected, outcome = -0.25, "collision"
                else:
                    expected = -0.1 + d / 2 if d < 0.2 else (1.0 if reached else 0.0)
                    outcome = "success" if reached else None
                    if outcome is None and s1.time >= cfg.effective_time_limit:
                        outcome = "timeout"
            assert reward == pytest.approx(expected, abs=1e-12)
            assert info["outcome"] == outcome
            assert info["collision"] == (outcome == "collision")
            assert info["goal"] == (outcome == "success")
            assert info["timeout"] == (outcome == "timeout")
            assert term == (outcome in ("collision", "success"))
            assert trunc == (outcome == "timeout")
            assert info["time"] == s1.time == s0.time + dt and info["steps"] == s1.steps
            seen_events.add(outcome)
            if info["danger"]:
                seen_events.add("danger")
            if term or trunc:
                break
    assert {"collision", "success", "danger", None} <= seen_events


def test_time_outs():
    env = CrowdEnv("fapl", humans=0)
    env.reset(seed=0)
    for k in range(1, 101):
        _, r, term, trunc, info = env.step(np.zeros(2, dtype=np.float32))
        assert r == 0.0 and not term and trunc == (k == 100)
    assert info["outcome"] == "timeout" and info["time"] == 25.0 and info["steps"] == 100
    env = CrowdEnv("crowdnav", humans=0)
    env.reset(seed=0)
    for k in range(1, 98):
        _, r, term, trunc, info = env.step(np.zeros(2, dtype=np.float32))
        assert trunc == (k == 97) and not term
    # CrowdNav's early check: the step starting at 24 s times out.
    assert info["outcome"] == "timeout" and info["time"] == 24.25
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, dtype=np.float32))


@pytest.mark.parametrize("preset", PRESETS)
def test_reaching_the_goal_ends_with_the_success_reward(preset):
    env = CrowdEnv(preset, humans=0)
    env.reset(seed=0)
    s = env.full_state()
    route = float(np.hypot(*(s.robot.goal - s.robot.position)))
    total, steps = 0.0, 0
    while True:
        _, r, term, trunc, info = env.step(goal_action(env))
        total += r
        steps += 1
        if term or trunc:
            break
    assert term and info["outcome"] == "success" and r == 1.0 and total == 1.0
    # The same straight line in 1-D: 1 m/s, then goal - position within 1 m, until the
    # end point of a step is closer than the radius.
    d, expected = route, 0
    while True:
        expected += 1
        d -= min(1.0, d) * 0.25
        if d < 0.3:
            break
    assert steps == expected


def test_action_clipping_per_preset():
    env = CrowdEnv("fapl", humans=0)
    env.reset(seed=0)
    env.step(np.array([3.0, 4.0], dtype=np.float32))
    assert np.allclose(env.full_state().robot.velocity, [0.6, 0.8], rtol=0, atol=1e-15)
    assert env.step_record.action == pytest.approx((0.6, 0.8), abs=1e-15)
    # CrowdNav applies actions unchanged (its ORCA robot can exceed v_pref by ~1e-4).
    env = CrowdEnv("crowdnav", humans=0)
    env.reset(seed=0)
    env.step(np.array([1.2, 0.5]))
    assert env.full_state().robot.velocity.tolist() == [1.2, 0.5]
    env = CrowdEnv("crowdnav", humans=0, clip_action=True)
    env.reset(seed=0)
    env.step(np.array([3.0, 4.0]))
    assert np.allclose(env.full_state().robot.velocity, [0.6, 0.8], atol=1e-15)


# ----------------------------------------------------------------- privileged access


def test_step_record_holds_the_start_of_the_step():
    env = CrowdEnv("fapl", humans=6)
    env.reset(seed=2)
    assert env.step_record is None
    for _ in range(30):
        before = env.full_state()
        _, reward, _, _, info = env.step(np.array([0.2, 0.9], dtype=np.float32))
        rec = env.step_record
        assert isinstance(rec, StepRecord)
        assert rec.step == before.steps and rec.t == before.time
        assert rec.robot.position == tuple(before.robot.position)
        assert rec.robot.heading == before.robot.heading
        assert rec.humans.position == tuple(map(tuple, before.humans.position))
        assert rec.humans.visible == tuple(before.humans.visible.tolist())
        assert rec.humans.heading == tuple(before.humans.heading.tolist())
        assert rec.action == (np.float32(0.2).item(), np.float32(0.9).item())  # |a| < v_max
        assert rec.reward == reward
        ev = rec.events
        assert (ev.collision, ev.goal, ev.timeout, ev.discomfort) == (
            info["collision"],
            info["goal"],
            info["timeout"],
            info["discomfort"],
        )
        assert ev.min_distance == info["min_distance"]
        assert StepRecord.from_json(json.loads(json.dumps(rec.to_json()))) == rec
    state = env.full_state()
    state.humans.position[:] = 1e6  # copies: the env is unaffected
    assert env.full_state().humans.position.max() < 1e5


def test_render_rgb_array():
    env = CrowdEnv("fapl", humans=5, render_mode="rgb_array")
    env.reset(seed=0)
    frame0 = env.render()
    for _ in range(5):
        env.step(goal_action(env))
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape == frame0.shape and not np.array_equal(frame, frame0)
    assert len(env.episode_history) == 5


# ------------------------------------------------------------------------ bad input


@pytest.mark.parametrize(
    "action,match",
    [
        (np.array([np.nan, 0.0]), "finite.*nan"),
        (np.array([0.0, np.inf]), "finite.*inf"),
        (np.zeros(3), r"shape \(2,\).*\(3,\)"),
        (np.zeros((1, 2)), r"shape \(2,\).*\(1, 2\)"),
        ("fast", "action"),
        (None, "action"),
    ],
)
def test_bad_actions_raise_value_error(action, match):
    env = CrowdEnv("fapl", humans=3)
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"preset": "socialforce"}, "socialforce"),
        ({"preset": "fapl", "humans": -1}, "humans must be >= 0, got -1"),
        ({"preset": "crowdnav", "humans": -3}, "-3"),
        ({"preset": "fapl", "humans": 2.5}, "2.5"),
        ({"preset": "fapl", "humans": True}, "True"),
        ({"preset": "fapl", "circle_radius": 3.0}, "circle_radius"),
        ({"preset": "fapl", "time_step": -0.1}, "time_step"),
        ({"preset": "fapl", "fov": 0.0}, "fov"),
        ({"preset": "fapl", "radius_clip": (0.4, 0.2)}, "radius_clip"),
        ({"preset": "crowdnav", "orca_max_neighbors": -1}, "orca_max_neighbors"),
        ({"preset": "fapl", "render_mode": "human"}, "human"),
    ],
)
def test_bad_construction_raises_value_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CrowdEnv(**kwargs)


def test_bad_reset_options_raise_value_error():
    env = CrowdEnv("crowdnav", humans=5)
    with pytest.raises(ValueError, match="'speed'"):
        env.reset(options={"speed": 2})
    with pytest.raises(ValueError, match="-1"):
        env.reset(options={"case": -1})
    with pytest.raises(ValueError, match="'3'"):
        env.reset(options={"case": "3"})
    with pytest.raises(RuntimeError, match="reset"):
        CrowdEnv().step(np.zeros(2))


def test_impossible_crowds_raise_instead_of_looping():
    with pytest.raises(ValueError, match="could not place human"):
        CrowdEnv("crowdnav", humans=60, max_tries=500).reset(seed=0)
    with pytest.raises(ValueError, match="could not place human"):
        CrowdEnv("fapl", humans=200, arena_width=4.0, arena_height=4.0, max_tries=200).reset(seed=0)


def _same_obs(a, b):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.parametrize("preset, humans", [("fapl", 5), ("fapl", 10), ("crowdnav", 5)])
def test_observation_of_a_record_equals_the_envs(preset, humans):
    env = CrowdEnv(preset=preset, humans=humans)
    rng = np.random.default_rng(7)
    checked = 0
    episode = 0
    while checked < 150:
        obs, _ = env.reset(seed=100 + episode)
        episode += 1
        done = False
        while not done:
            # heads roughly to the goal with noise: long episodes, many FoV changes
            s = env.unwrapped.full_state()
            to_goal = s.robot.goal - s.robot.position
            a = to_goal / max(np.linalg.norm(to_goal), 1e-9) + rng.normal(0, 0.7, 2)
            nxt, _, term, trunc, _ = env.step(a)
            rec = env.step_record
            _same_obs(observation(rec.robot, rec.humans), obs)
            obs, done = nxt, term or trunc
            checked += 1


@pytest.mark.parametrize("preset", PRESETS)
def test_reward_of_events_is_the_envs_reward(preset):
    """The stored-events reward equals the env's, also with a preset's constants changed."""
    from envsim.events import reward_of_events

    env = CrowdEnv(preset, humans=6, discomfort_dist=0.4, time_step=0.2)
    rng = np.random.default_rng(1)
    got, want, episode = [], [], 0
    obs, _ = env.reset(seed=11)
    while len(want) < 400:
        to_goal = obs["robot"][8:10] - obs["robot"][4:6]
        a = to_goal / max(np.linalg.norm(to_goal), 1e-6) + rng.normal(0, 0.6, 2)
        obs, reward, term, trunc, info = env.step(a)
        got.append(
            reward_of_events(
                env.config, info["collision"], info["goal"], info["timeout"], info["min_distance"]
            )
        )
        want.append(reward)
        if term or trunc:
            episode += 1
            obs, _ = env.reset(seed=11 + episode)
    assert np.array_equal(np.array(got), np.array(want))
    assert (np.array(want) < 0).any()
