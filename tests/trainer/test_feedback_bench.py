"""bench/feedback.py end to end on its tiny budget (both parts), and the label-ratio definition."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch

from trainer.preference.milestones import labels_ratio, policy_at_milestones
from trainer.train import load_agent, snapshot_path

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def _bench():
    spec = importlib.util.spec_from_file_location("bench_feedback", ROOT / "bench" / "feedback.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_labels_ratio_is_the_first_fapl_milestone_at_apl_final_success_over_apl_labels():
    labels = [250, 500, 1000, 1500]
    apl = [0.1, 0.2, 0.3, 0.4]
    assert labels_ratio(labels, [0.2, 0.4, 0.5, 0.6], apl) == 500 / 1500  # reached at 500
    assert labels_ratio(labels, [0.4, 0.1, 0.1, 0.1], apl) == 250 / 1500  # equal counts
    assert labels_ratio(labels, [0.1, 0.2, 0.3, 0.4], apl) == 1.0  # only at the end
    assert labels_ratio(labels, [0.1, 0.2, 0.3, 0.39], apl) is None  # never
    # the first milestone that reaches it, even if FAPL drops below again later
    assert labels_ratio(labels, [0.0, 0.45, 0.3, 0.3], apl) == 500 / 1500
    with pytest.raises(ValueError, match="one success rate per milestone"):
        labels_ratio(labels, [0.1, 0.2], apl)
    with pytest.raises(ValueError, match="must increase"):
        labels_ratio([500, 250], [0.1, 0.2], [0.1, 0.2])


def test_the_feedback_benchmark_runs_both_parts_on_a_tiny_budget(tmp_path, capsys):
    bench = _bench()
    out, runs = tmp_path / "feedback.json", tmp_path / "runs"
    assert bench.main(["--budget", "tiny", "--out", str(out), "--runs", str(runs)]) == 0
    data = json.loads(out.read_text())
    assert json.loads(capsys.readouterr().out) == data  # the same JSON on stdout
    milestones = [10, 20, 30]
    assert data["labels"] == milestones
    for key in ("fapl_success", "apl_success", "fapl_discomfort", "apl_discomfort"):
        assert len(data[key]) == len(milestones), key
        assert all(0 <= v <= 1 for v in data[key]), key
    ratio = data["labels_ratio_fapl_over_apl"]
    assert ratio == labels_ratio(milestones, data["fapl_success"], data["apl_success"])
    assert data["spearman_labels"] == [10, 20]
    for key in ("spearman_disagreement", "spearman_uniform", "collision_auc_disagreement"):
        assert len(data[key]) == len(data["spearman_labels"]), key
    for key in ("command", "cpu", "date", "wall_s", "shrunk"):
        assert data[key], key
    assert data["command"].startswith("python bench/feedback.py --budget tiny")
    assert {row["what"] for row in data["shrunk"]} >= {
        "part 2 policy_humans",
        "part 2 APL episodes",
    }
    for png in ("feedback-spearman.png", "feedback-success.png", "feedback-discomfort.png"):
        assert (tmp_path / png).stat().st_size > 1000, png
    assert sorted(data["plots"]) == sorted(
        ["feedback-spearman.png", "feedback-success.png", "feedback-discomfort.png"]
    )
    # one run per method and seed, a snapshot per milestone with exactly that many labels
    assert sorted((r["method"], r["seed"]) for r in data["policy_runs"]) == [
        ("apl", 0),
        ("fapl", 0),
    ]
    for run in data["policy_runs"]:
        assert [p["labels"] for p in run["points"]] == milestones
        steps = [p["global_step"] for p in run["points"]]
        assert steps == sorted(steps) and len(set(steps)) == len(steps)
        d = runs / f"{run['method']}-seed{run['seed']}"
        actors = [load_agent(snapshot_path(d, m)).state_dict()["actor"] for m in milestones]
        for a, b in zip(actors, actors[1:], strict=False):  # distinct policies
            assert any(not torch.equal(a[k], b[k]) for k in a)


def test_a_run_whose_episodes_end_before_its_labels_is_extended_until_they_are_used(tmp_path):
    # rounds every 200 transitions: 3 episodes (2 worlds, ~110 steps each) ask only 20 of 30
    cfg = _bench().policy_config("tiny", "apl", 2, 0, str(tmp_path / "apl"))
    cfg = cfg.replace(episodes=3, round_every=200)
    result = policy_at_milestones(cfg, [10, 20, 30], 2, 1000)
    assert result["episodes_added"] >= 1
    assert result["summary"]["preference"]["labels_used"] == 30
    assert result["summary"]["episodes"] >= 3 + result["episodes_added"]
    assert [p["labels"] for p in result["points"]] == [10, 20, 30]
    assert result["points"][-1]["global_step"] == result["summary"]["global_step"]
