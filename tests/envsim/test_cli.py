"""`fapl eval` / `fapl demo` end to end, and the evaluation runner behind them."""

from __future__ import annotations

import gzip
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

from envsim.evaluate import POLICIES, evaluate, register_policy

DATA = Path(__file__).resolve().parents[1] / "data" / "crowdnav_orca_cases.json.gz"
ROOT = Path(__file__).resolve().parents[2]


def fapl(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "fapl", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


@pytest.fixture(scope="module")
def crowdnav_reference():
    with gzip.open(DATA, "rt") as f:
        return json.load(f)


def test_eval_cli_matches_crowdnav_reference_cases(tmp_path, crowdnav_reference):
    # CrowdNav's own ORCA robot on its test cases 0..49 with 5 humans, run by CrowdNav:
    # every outcome, length, time and danger count must come out the same
    out = tmp_path / "report.json"
    p = fapl(
        "eval",
        "--scenario",
        "crowdnav",
        "--policy",
        "orca",
        "--humans",
        "5",
        "--episodes",
        "50",
        "--json",
        str(out),
        "--no-progress",
    )
    assert p.returncode == 0, p.stderr
    assert str(out) in p.stdout and "success" in p.stdout
    report = json.loads(out.read_text())
    ref = crowdnav_reference["settings"]["5"]
    eps = report["episodes"]
    assert [e["case"] for e in eps] == list(range(50))
    for e, c in zip(eps, ref, strict=True):
        assert (e["outcome"], e["steps"], e["time"], e["danger_steps"]) == (
            c["outcome"],
            c["steps"],
            c["time"],
            c["danger_steps"],
        ), f"case {c['case']}"
        assert {"discomfort_steps", "min_separation", "path_length", "jerk", "return"} <= set(e)
        assert 0 <= e["discomfort_steps"] <= e["steps"]
    m = report["metrics"]
    n_success = sum(c["outcome"] == "success" for c in ref)
    assert m["episodes"] == 50
    assert m["success_rate"] == pytest.approx(n_success / 50)
    assert m["mean_success_time"] == pytest.approx(
        sum(c["time"] for c in ref if c["outcome"] == "success") / n_success
    )
    # the pooled discomfort frequency is recomputable from the records
    assert m["discomfort_frequency"] == pytest.approx(
        sum(e["discomfort_steps"] for e in eps) / sum(e["steps"] for e in eps)
    )
    assert report["settings"]["preset"] == "crowdnav" and report["settings"]["humans"] == 5


def test_eval_cli_rejects_bad_arguments(tmp_path):
    out = tmp_path / "r.json"
    p = fapl("eval", "--scenario", "mars", "--json", str(out))
    assert p.returncode == 2 and "mars" in p.stderr
    p = fapl("eval", "--humans", "-3", "--json", str(out))
    assert p.returncode == 2 and "-3" in p.stderr
    p = fapl("eval", "--policy", "teleport", "--episodes", "1", "--json", str(out))
    assert p.returncode == 2 and "teleport" in p.stderr and "orca" in p.stderr
    assert not out.exists()


def test_demo_writes_animation_and_last_frame(tmp_path):
    p = fapl("demo", "--out", str(tmp_path / "demo"), "--humans", "5", "--steps", "12")
    assert p.returncode == 0, p.stderr
    gif, png = tmp_path / "demo" / "episode.gif", tmp_path / "demo" / "last_frame.png"
    assert str(gif) in p.stdout and str(png) in p.stdout
    with Image.open(gif) as im:
        assert im.n_frames == 13  # the start and one frame after each of the 12 steps
        size = im.size
    with Image.open(png) as im:
        assert im.size == size and im.mode == "RGB"


def test_results_do_not_depend_on_the_batch_size():
    # each case depends only on its index, so one world at a time or seven together agree
    a = evaluate("fapl", "orca", 5, 9, first_case=3, num_envs=1).to_json()
    b = evaluate("fapl", "orca", 5, 9, first_case=3, num_envs=7).to_json()
    assert a["episodes"] == b["episodes"]
    assert [e["case"] for e in a["episodes"]] == list(range(3, 12))
    assert a["metrics"] == b["metrics"]


def test_random_policy_is_seeded_per_case():
    a = evaluate("crowdnav", "random", 5, 6, seed=1, num_envs=3).to_json()["episodes"]
    b = evaluate("crowdnav", "random", 5, 6, seed=1, num_envs=6).to_json()["episodes"]
    c = evaluate("crowdnav", "random", 5, 6, seed=2, num_envs=3).to_json()["episodes"]
    assert a == b
    assert a != c


def test_straight_policy_without_humans_by_hand():
    # CrowdNav's robot goes from (0, -4) to (0, 4) at 1 m/s, 0.25 m a step; the goal counts
    # as reached when the step ends within 0.3 m of it: after step 31, at y = 3.75
    rep = evaluate("crowdnav", "straight", 0, 2)
    for r in rep.results:
        assert (r.outcome, r.steps, r.time) == ("success", 31, 7.75)
        assert r.path_length == pytest.approx(7.75)
        assert r.jerk == pytest.approx(0.0, abs=1e-6)  # constant velocity all the way
        assert r.min_separation == math.inf and r.discomfort_steps == 0
    assert rep.metrics["discomfort_frequency"] == 0.0
    assert rep.to_json()["episodes"][0]["min_separation"] is None  # JSON has no inf


def test_straight_policy_ignores_the_humans():
    # fapl draws the robot's start and goal first, so case k has the same route with 0 or 5
    # humans; "straight" drives it at 1 m/s whatever the crowd does: with humans it covers
    # the same line at the same pace until it reaches the goal or runs into someone
    alone = evaluate("fapl", "straight", 0, 20, first_case=1000).results
    crowd = evaluate("fapl", "straight", 5, 20, first_case=1000).results
    for a, c in zip(alone, crowd, strict=True):
        assert a.outcome == "success"
        assert c.jerk == pytest.approx(0.0, abs=1e-6)  # it never swerves or brakes
        if c.outcome == "success":
            assert c.steps == a.steps and c.path_length == pytest.approx(a.path_length)
        else:
            assert c.outcome == "collision" and c.steps < a.steps
            assert c.path_length == pytest.approx(0.25 * c.steps)
    assert {c.outcome for c in crowd} == {"success", "collision"}


def test_evaluate_rejects_bad_values():
    with pytest.raises(ValueError, match="scenario"):
        evaluate("moon", "orca", 5, 1)
    with pytest.raises(ValueError, match="episodes"):
        evaluate("fapl", "orca", 5, 0)
    with pytest.raises(ValueError, match="humans"):
        evaluate("fapl", "orca", -1, 1)
    with pytest.raises(ValueError, match="unknown policy"):
        evaluate("fapl", "warp", 5, 1)
    with pytest.raises(ValueError, match="new non-empty"):
        register_policy("orca", POLICIES["orca"])


def test_every_preset_option_takes_the_one_list_and_scenario_still_works():
    import argparse

    from envsim.scenarios import PRESETS
    from fapl.cli import build_parser

    parser = build_parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for argv in (
        ["eval", "--json", "-"],
        ["demo", "--out", "x"],
        ["baseline", "sarl", "--out", "x"],
    ):
        for name in PRESETS:
            assert parser.parse_args([*argv, "--preset", name]).preset == name
        assert parser.parse_args(argv).preset == "fapl"
    for command in ("eval", "demo", "train", "baseline"):
        text = commands.choices[command].format_help()
        assert "--preset" in text and "--scenario" not in text, command
        assert all(name in text for name in PRESETS), command
    # the old name of eval's and demo's option, hidden, warns and still selects the preset
    p = fapl("eval", "--scenario", "crowdnav", "--humans", "0", "--episodes", "1", "--json", "-")
    assert p.returncode == 0, p.stderr
    assert "--scenario is deprecated; use --preset" in p.stderr
    assert json.loads(p.stdout)["settings"]["preset"] == "crowdnav"
