"""`fapl experiment paper`: a tiny-budget experiment end to end (every method trained,
evaluated on the same test cases, the report with both tables, the plots, results.json),
skipping finished runs, resuming interrupted ones, and its errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from fapl.cli import main
from trainer.baselines.train import BaselineConfig
from trainer.experiment.budgets import BUDGETS, TEST_FIRST_CASE, shrunk
from trainer.experiment.paper import LABELS, METHODS


@pytest.fixture(autouse=True)
def _threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def _rows(md: str, heading: str) -> dict[str, list[str]]:
    """The first markdown table after ``heading``: first cell -> the other cells."""
    table: list[str] = []
    for ln in md.split(heading, 1)[1].splitlines():
        if ln.startswith("|"):
            table.append(ln)
        elif table:
            break
    assert table, heading
    return {
        c[0]: c[1:] for c in ([x.strip() for x in ln.strip("|").split("|")] for ln in table[2:])
    }


def _number(cell: str) -> float | None:
    return None if cell == "n/a" else float(cell.split(" ")[0])


def test_tiny_experiment_end_to_end_resumes_and_skips(tmp_path, capsys):
    out = tmp_path / "exp"
    argv = ["experiment", "paper", "--budget", "tiny", "--out", str(out), "--humans", "2"]
    assert main(argv) == 0
    said = capsys.readouterr().out
    nm = len(METHODS)
    assert f"[{nm}/{nm}] fapl-2" in said and "elapsed" in said

    results = json.loads((out / "results.json").read_text())
    runs = results["runs"]
    assert sorted(runs) == sorted(f"{m}-2" for m in METHODS)
    k = BUDGETS["tiny"].test_episodes
    for name, r in runs.items():
        assert r["metrics"]["episodes"] == k, name
        assert r["test_cases"] == [TEST_FIRST_CASE, TEST_FIRST_CASE + k - 1]
        assert (out / "runs" / name / "run.json").is_file()
        cases = [
            e["case"]
            for e in json.loads((out / "runs" / name / "eval.json").read_text())["episodes"]
        ]
        assert cases == list(range(TEST_FIRST_CASE, TEST_FIRST_CASE + k))  # same cases for all
        if r["method"] != "orca":
            assert r["learning_curve"], name
    assert runs["sarl-2"]["config"]["query_env"] is False  # the honest look-ahead
    mp = runs["rgl-mp-2"]["config"]  # RGL's model-predictive variant, its paper's best
    assert (mp["model"], mp["planning_depth"], mp["planning_width"]) == ("rgl-mp", 2, 2)
    assert runs["rgl-2"]["config"]["planning_depth"] == 1

    # report.md: both tables, every number from results.json
    md = (out / "report.md").read_text()
    assert (
        "fapl experiment paper --budget tiny" in md
        and results["invocations"][0]["cpu"]["cpu_model"] in md
    )
    time_rows = _rows(md, "Time (s):")
    disc_rows = _rows(md, "Discomfort frequency")
    fig5 = _rows(md, "## Fig. 5")
    for m in METHODS:
        metrics = runs[f"{m}-2"]["metrics"]
        t = _number(time_rows[LABELS[m]][0])
        if metrics["mean_success_time"] is None:
            assert t is None
        else:
            assert t == pytest.approx(metrics["mean_success_time"], abs=0.006)
        assert _number(disc_rows[LABELS[m]][0]) == pytest.approx(
            metrics["discomfort_frequency"], abs=0.0006
        )
    assert time_rows["SARL"][1] == "n/a"  # no paper value at 2 humans
    assert len(fig5) == len(METHODS)
    success = float(fig5["FAPL"][1].split(" ")[0])
    assert success == pytest.approx(runs["fapl-2"]["metrics"]["success_rate"], abs=0.0006)
    assert "## Learning curves" in md and "## What the `tiny` budget shrank" in md
    code = results["invocations"][0]["code"]  # the checkout's commit, + when it has changes
    assert code is None or (len(code.rstrip("+")) == 40 and f"- code: {code}" in md)
    for png in ["table1.png", "fig5.png", *[f"curve-{m}.png" for m in METHODS[1:]]]:
        assert f"({png})" in md
        with Image.open(out / png) as im:
            pixels = np.asarray(im.convert("RGB"))
        assert pixels.shape[0] > 100 and pixels.shape[1] > 100
        assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 10, png  # not blank

    # the ORCA row is `fapl eval --policy orca` on the same cases, exactly
    orca = tmp_path / "orca.json"
    assert main(["eval", "--policy", "orca", "--humans", "2", "--episodes", str(k)]
                + ["--first-case", str(TEST_FIRST_CASE), "--json", str(orca), "--no-progress"]) == 0  # fmt: skip
    evaluated = json.loads(orca.read_text())
    assert evaluated["metrics"] == runs["orca-2"]["metrics"]
    assert evaluated["intervals"] == runs["orca-2"]["intervals"]

    # run again: every run is skipped, nothing is rewritten
    finals = sorted((out / "runs").glob("*/run.json"))
    mtimes = [p.stat().st_mtime_ns for p in finals]
    capsys.readouterr()
    assert main(argv) == 0
    said = capsys.readouterr().out
    assert said.count("finished earlier, skipped") == len(METHODS)
    assert [p.stat().st_mtime_ns for p in finals] == mtimes
    assert "- 2 invocations into this directory:" in (out / "report.md").read_text()

    # an interrupted FAPL run resumes from its checkpoint, an unfinished baseline starts
    # again; both give what the uninterrupted runs gave (seeded)
    for name, marker in (("fapl-2", "summary.json"), ("sarl-2", "sarl-summary.json")):
        (out / "runs" / name / "run.json").unlink()
        (out / "runs" / name / marker).unlink()
    assert main(argv) == 0
    said = capsys.readouterr().out
    assert said.count("finished earlier, skipped") == len(METHODS) - 2
    assert "fapl-2: resuming from its checkpoint" in said
    assert "sarl-2: an unfinished training run: starting it again from scratch" in said
    again = json.loads((out / "results.json").read_text())["runs"]
    for name in ("fapl-2", "sarl-2"):
        assert again[name]["metrics"] == runs[name]["metrics"]
        assert again[name]["attempts"] == 2

    # another budget or seed in the same directory: a clear error, nothing runs
    for other in (["--budget", "small"], ["--budget", "tiny", "--seed", "1"]):
        assert main(["experiment", "paper", "--out", str(out), *other]) == 2
        assert "holds a 'tiny' experiment with seed 0" in capsys.readouterr().err


def test_budget_is_required_and_checked(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["experiment", "paper", "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert "--budget" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["experiment", "paper", "--budget", "huge", "--out", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "invalid choice: 'huge'" in err and "tiny" in err and "full" in err
    with pytest.raises(SystemExit):
        main(["experiment", "paper", "--budget", "tiny", "--out", str(tmp_path), "--humans", "5,x"])
    assert "crowd sizes" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_shrunk_is_derived_from_the_configs():
    assert shrunk(BUDGETS["full"]) == []
    rows = {r["what"]: r for r in shrunk(BUDGETS["small"])}
    assert rows["test_episodes"] == {"what": "test_episodes", "full": 500, "budget": 100}
    assert rows["CADRL/SARL/RGL/RGL-MP rl_episodes"]["full"] == 10000
    # small keeps the paper's 1,500 labels (in fewer, larger rounds)
    assert "FAPL labels" not in rows and "APL labels" not in rows
    assert rows["FAPL labels_per_round"] == {
        "what": "FAPL labels_per_round",
        "full": 50,
        "budget": 250,
    }
    assert rows["APL sac.hidden_sizes"]["budget"] == [64, 64] and "APL sac.tau" not in rows
    assert "FAPL demos" in rows and "APL episodes" in rows


def test_the_honest_lookahead_is_the_fapl_presets_default(tmp_path):
    assert BaselineConfig(preset="fapl").query_env is False
    assert BaselineConfig(preset="crowdnav").query_env is True
    assert BaselineConfig(preset="fapl", query_env=True).query_env is True
    with pytest.raises(ValueError, match="query_env"):
        BaselineConfig(query_env="yes")
    small = ["--il-episodes", "2", "--il-epochs", "1", "--rl-episodes", "1", "--num-envs", "1"]
    for flags, expect in (([], False), (["--query-env"], True)):
        out = tmp_path / str(expect)
        assert main(["baseline", "cadrl", "--out", str(out), *small, *flags]) == 0
        assert torch.load(out / "cadrl.pt", weights_only=False)["query_env"] is expect


def test_the_claims_say_when_a_low_discomfort_comes_from_not_navigating():
    from trainer.experiment.report import _shape

    def run(disc, success, timeout, time):
        m = {"discomfort_frequency": disc, "success_rate": success, "timeout_rate": timeout}
        return {"metrics": {**m, "mean_success_time": time, "episodes": 100}}

    runs = {f"{m}-5": run(0.05, 0.5, 0.0, 20.0) for m in METHODS[1:]}
    runs["rgl-5"] = run(0.09, 0.6, 0.0, 18.0)  # fastest and most intrusive, as the paper
    runs["fapl-5"] = run(0.01, 0.7, 0.1, 21.0)
    line, fastest = _shape(runs, (5,))
    assert "lowest discomfort **FAPL** (paper: FAPL) — holds;" in line
    assert "(paper: RGL both) — holds" in line and "did not learn" not in fastest
    assert "RGL, 18.00 s) is over its 60 successful test cases" in fastest
    runs["fapl-5"] = run(0.001, 0.0, 0.9, None)  # waits: no discomfort, no success
    line, lazy, fastest = _shape(runs, (5,))
    assert "holds, but only by not navigating" in line
    assert "FAPL (time-out 90%, success 0%)" in lazy and "says nothing about comfort" in lazy
    assert fastest.endswith("; FAPL has none")
