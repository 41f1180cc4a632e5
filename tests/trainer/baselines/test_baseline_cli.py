"""`fapl baseline` trains and saves; `fapl eval --policy PATH` evaluates a saved baseline
or a saved SAC agent; a policy name still works and a bad path fails cleanly."""

from __future__ import annotations

import json

import torch

from fapl.cli import main

torch.set_num_threads(1)


def test_train_then_eval_a_baseline_checkpoint(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(
        ["baseline", "rgl", "--out", str(out), "--il-episodes", "8", "--il-epochs", "2"]
        + ["--rl-episodes", "2", "--train-batches", "2", "--num-envs", "2", "--no-query-env"]
    )
    assert rc == 0
    assert (out / "rgl.pt").is_file()
    saved = torch.load(out / "rgl.pt", weights_only=False)
    assert saved["model"] == "rgl" and saved["query_env"] is False
    summary = json.loads((out / "rgl-summary.json").read_text())
    assert len(summary["rl_outcomes"]) == 2
    report = tmp_path / "eval.json"
    rc = main(["eval", "--policy", str(out / "rgl.pt"), "--humans", "7", "--episodes", "3"]
              + ["--json", str(report), "--no-progress"])  # fmt: skip
    assert rc == 0
    payload = json.loads(report.read_text())
    assert payload["settings"]["policy"] == "ValuePolicy"
    assert payload["metrics"]["episodes"] == 3


def test_eval_loads_a_sac_agent_and_names_still_work(tmp_path):
    from trainer.obs import ObsSpec
    from trainer.sac import SAC, SACConfig

    torch.manual_seed(0)
    agent = SAC(ObsSpec(5), 2, SACConfig())
    torch.save(agent.state_dict(), tmp_path / "best_agent.pt")
    report = tmp_path / "sac.json"
    rc = main(["eval", "--policy", str(tmp_path / "best_agent.pt"), "--humans", "5"]
              + ["--episodes", "2", "--json", str(report), "--no-progress"])  # fmt: skip
    assert rc == 0
    assert json.loads(report.read_text())["settings"]["policy"] == "SACEvalPolicy"
    # wrong crowd size for a SAC agent: a clean error
    rc = main(["eval", "--policy", str(tmp_path / "best_agent.pt"), "--humans", "6"]
              + ["--episodes", "2", "--json", str(report), "--no-progress"])  # fmt: skip
    assert rc == 2
    junk = tmp_path / "junk.pt"
    torch.save({"hello": 1}, junk)
    assert main(["eval", "--policy", str(junk), "--episodes", "1", "--json", "-"]) == 2
    text = tmp_path / "notes.txt"
    text.write_text("not a checkpoint\n")
    assert main(["eval", "--policy", str(text), "--episodes", "1", "--json", "-"]) == 2
    assert main(["eval", "--policy", str(tmp_path), "--episodes", "1", "--json", "-"]) == 2
    rc = main(["eval", "--policy", "straight", "--episodes", "1", "--json", str(report)])
    assert rc == 0
