"""envsim.metrics: hand-computed values, the documented formulas, and bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from envsim.metrics import (
    OUTCOMES,
    EpisodeResult,
    discomfort_frequency,
    episode_result,
    jerk,
    mean_success_time,
    path_length,
    rates,
    summarize,
)


def result(**kw):
    base = dict(
        case=0,
        outcome="success",
        time=10.0,
        steps=40,
        discomfort_steps=0,
        min_separation=0.5,
        path_length=10.0,
        jerk=0.0,
    )
    base.update(kw)
    return EpisodeResult(**base)


def test_summary_of_three_hand_computed_episodes():
    rs = [
        result(
            case=0,
            outcome="success",
            time=10.0,
            steps=40,
            discomfort_steps=4,
            min_separation=0.25,
            path_length=10.0,
            jerk=1.0,
        ),
        result(
            case=1,
            outcome="collision",
            time=2.5,
            steps=10,
            discomfort_steps=5,
            min_separation=-0.1,
            path_length=2.0,
            jerk=3.0,
        ),
        result(
            case=2,
            outcome="success",
            time=12.0,
            steps=48,
            discomfort_steps=0,
            min_separation=0.9,
            path_length=12.0,
            jerk=math.nan,
        ),
        result(
            case=3,
            outcome="timeout",
            time=25.0,
            steps=100,
            discomfort_steps=2,
            min_separation=math.inf,
            path_length=5.0,
            jerk=2.0,
        ),
    ]
    s = summarize(rs)
    assert s["episodes"] == 4
    assert (s["success_rate"], s["collision_rate"], s["timeout_rate"]) == (0.5, 0.25, 0.25)
    assert s["mean_success_time"] == pytest.approx(11.0)  # successes only: (10 + 12) / 2
    # pooled: (4 + 5 + 0 + 2) / (40 + 10 + 48 + 100); the time-out counts all its 100 steps
    assert s["discomfort_frequency"] == pytest.approx(11 / 198)
    assert s["discomfort_frequency_episode_mean"] == pytest.approx((0.1 + 0.5 + 0 + 0.02) / 4)
    assert s["total_steps"] == 198 and s["discomfort_steps"] == 11
    assert s["min_separation_mean"] == pytest.approx((0.25 - 0.1 + 0.9) / 3)  # inf excluded
    assert s["min_separation_min"] == pytest.approx(-0.1)
    assert s["path_length_mean"] == pytest.approx(11.0)  # successes only
    assert s["jerk_mean"] == pytest.approx(2.0)  # nan (undefined) excluded
    json.dumps(s, allow_nan=False)  # JSON-ready


def test_no_success_gives_none_not_zero():
    rs = [result(outcome="collision"), result(outcome="timeout")]
    assert mean_success_time(rs) is None
    s = summarize(rs)
    assert s["mean_success_time"] is None and s["path_length_mean"] is None
    assert s["success_rate"] == 0.0


def test_path_length_and_jerk_by_hand():
    # a 3-4-5 right angle: 3 m east then 4 m north
    assert path_length([[0, 0], [3, 0], [3, 4]]) == pytest.approx(7.0)
    assert path_length([[1, 2]]) == 0.0
    # constant velocity and constant acceleration have zero jerk
    t = np.arange(6)[:, None] * 0.25
    assert jerk(np.hstack([t, 2 * t]), 0.25) == pytest.approx(0.0, abs=1e-9)
    assert jerk(np.hstack([t**2, 0 * t]), 0.25) == pytest.approx(0.0, abs=1e-9)
    # x = t^3 has third derivative 6 everywhere, and the third difference is exact for cubics
    assert jerk(np.hstack([t**3, 0 * t]), 0.25) == pytest.approx(6.0)
    # one velocity switch from (1,0) to (0,1) m/s at dt=0.5: positions 0,(.5,0),(.5,.5),(.5,1)
    # third difference = p3 - 3p2 + 3p1 - p0 = (0.5-1.5+1.5, 1-1.5) = (0.5,-0.5) -> /dt^3
    p = [[0, 0], [0.5, 0], [0.5, 0.5], [0.5, 1.0]]
    assert jerk(p, 0.5) == pytest.approx(math.hypot(0.5, 0.5) / 0.125)
    assert math.isnan(jerk(p[:3], 0.5))


def test_episode_result_from_step_data():
    pos = [[0, 0], [0, 1], [0, 2], [0, 3], [0, 4]]
    md = [1.0, 0.29, 0.1, 0.5]
    r = episode_result(7, "success", dt=0.25, positions=pos, min_distances=md)
    assert r.case == 7 and r.steps == 4 and r.time == pytest.approx(1.0)
    assert r.discomfort_steps == 2  # 0.29 and 0.1 are < 0.3 m
    assert r.min_separation == pytest.approx(0.1)
    assert r.path_length == pytest.approx(4.0)
    assert r.jerk == pytest.approx(0.0)
    # an explicit discomfort flag wins over the threshold (the env's info["discomfort"])
    r2 = episode_result(
        7,
        "success",
        dt=0.25,
        positions=pos,
        min_distances=md,
        discomfort=[True, True, True, False],
        time=1.25,
    )
    assert r2.discomfort_steps == 3 and r2.time == 1.25
    no_humans = episode_result(0, "success", dt=0.25, positions=pos, min_distances=[math.inf] * 4)
    assert no_humans.min_separation == math.inf and no_humans.to_json()["min_separation"] is None


def test_json_round_trip():
    r = result(min_separation=math.inf, jerk=math.nan)
    d = r.to_json()
    assert d["min_separation"] is None and d["jerk"] is None
    json.dumps(d, allow_nan=False)
    back = EpisodeResult.from_json(d)
    assert back.min_separation == math.inf and math.isnan(back.jerk)
    assert EpisodeResult.from_json(result().to_json()) == result()


@pytest.mark.parametrize(
    ("field", "value", "match"),
    [
        ("outcome", "win", "outcome"),
        ("steps", 0, "steps"),
        ("steps", 2.0, "steps"),
        ("case", -1, "case"),
        ("discomfort_steps", 41, "discomfort_steps"),
        ("discomfort_steps", -1, "discomfort_steps"),
        ("time", math.nan, "time"),
        ("time", -1.0, "time"),
        ("min_separation", math.nan, "min_separation"),
        ("path_length", -0.5, "path_length"),
        ("jerk", -1.0, "jerk"),
        ("jerk", "big", "jerk"),
    ],
)
def test_bad_episode_fields_raise_naming_the_value(field, value, match):
    with pytest.raises(ValueError, match=match):
        result(**{field: value})


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="at least one"):
        summarize([])
    with pytest.raises(ValueError, match=r"results\[1\]"):
        rates([result(), {"outcome": "success"}])
    with pytest.raises(ValueError, match="shape"):
        path_length([1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="finite"):
        path_length([[0, 0], [math.nan, 1]])
    with pytest.raises(ValueError, match="dt"):
        jerk([[0, 0]] * 5, 0.0)
    with pytest.raises(ValueError, match="min_distances"):
        episode_result(0, "success", dt=0.25, positions=[[0, 0], [1, 0]], min_distances=[1, 2])


@settings(max_examples=50, deadline=None)
@given(st.lists(st.sampled_from(OUTCOMES), min_size=1, max_size=60))
def test_rates_sum_to_one_and_count_outcomes(outcomes):
    rs = [result(case=i, outcome=o) for i, o in enumerate(outcomes)]
    r = rates(rs)
    assert math.fsum(r.values()) == pytest.approx(1.0)
    assert r["collision_rate"] * len(rs) == pytest.approx(outcomes.count("collision"))


@settings(max_examples=50, deadline=None)
@given(
    st.floats(-10, 10),
    st.floats(-10, 10),
    st.floats(0, 2 * math.pi),
    st.floats(0.0, 2.0),
    st.integers(1, 50),
)
def test_straight_line_path_length_and_zero_jerk(x0, y0, angle, speed, steps):
    # a robot moving at constant velocity covers speed * dt * steps and has no jerk
    dt = 0.25
    k = np.arange(steps + 1)[:, None]
    p = np.array([x0, y0]) + k * dt * speed * np.array([math.cos(angle), math.sin(angle)])
    assert path_length(p) == pytest.approx(speed * dt * steps, abs=1e-9)
    if steps >= 3:
        assert jerk(p, dt) == pytest.approx(0.0, abs=1e-6)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.integers(1, 200), st.floats(0, 1)), min_size=1, max_size=30))
def test_discomfort_frequency_is_pooled_and_bounded(eps):
    rs = [result(steps=n, discomfort_steps=int(f * n)) for n, f in eps]
    f = discomfort_frequency(rs)
    assert 0.0 <= f <= 1.0
    assert f == pytest.approx(sum(int(f_ * n) for n, f_ in eps) / sum(n for n, _ in eps))


def test_bootstrap_intervals_contain_the_estimate_and_shrink_with_more_episodes():
    from envsim.metrics import INTERVAL_METRICS, bootstrap_intervals

    rng = np.random.default_rng(0)

    def sample(n):
        out = []
        for k in range(n):
            o = ["success", "collision", "timeout"][rng.choice(3, p=[0.7, 0.2, 0.1])]
            steps = int(rng.integers(20, 120))
            out.append(
                EpisodeResult(
                    k,
                    o,
                    steps * 0.25,
                    steps,
                    int(rng.integers(0, steps // 4)),
                    float(rng.normal(0.3, 0.1)),
                    float(rng.uniform(15, 25)),
                    float(rng.uniform(0, 5)),
                )  # fmt: skip
            )
        return out

    small, large = sample(50), sample(800)
    for rs in (small, large):
        m, ci = summarize(rs), bootstrap_intervals(rs)
        assert set(ci) == set(INTERVAL_METRICS)
        for key, (lo, hi) in ci.items():
            assert lo <= m[key] <= hi, key
        assert bootstrap_intervals(rs) == ci  # reproducible
    a, b = bootstrap_intervals(small), bootstrap_intervals(large)
    for key in INTERVAL_METRICS:
        assert b[key][1] - b[key][0] < a[key][1] - a[key][0], key
    # a binomial rate: the interval is about +-1.96 sqrt(p (1 - p) / n)
    p = summarize(large)["success_rate"]
    half = (b["success_rate"][1] - b["success_rate"][0]) / 2
    assert abs(half - 1.96 * (p * (1 - p) / 800) ** 0.5) < 0.01
    # no success: no interval for the time to goal
    none = [r for r in small if r.outcome != "success"]
    assert bootstrap_intervals(none)["mean_success_time"] is None
