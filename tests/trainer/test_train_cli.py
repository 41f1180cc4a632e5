"""`fapl train`: bad configs fail at start-up naming the field (exit 2, stderr); a tiny run
and its resume through the command line."""

from __future__ import annotations

import json
import queue
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from fapl.cli import main
from fapl.process import default_sigint
from trainer.config import TrainConfig
from trainer.logging import WALL_CLOCK_KEYS, read_metrics

TINY = [
    "--humans", "2", "--num-envs", "2", "--demos", "1", "--learning-starts", "32",
    "--batch-size", "16", "--buffer-capacity", "3000", "--updates-per-step", "0.1",
    "--eval-every", "2", "--eval-episodes", "2", "--hidden-sizes", "16,16",
    "--no-progress", "--no-tensorboard", "--log-every", "5",
]  # fmt: skip


@pytest.mark.parametrize(
    "argv, field",
    [
        (["--episodes", "-1"], "TrainConfig.episodes"),
        (["--humans", "-3"], "TrainConfig.humans"),
        (["--reward", "learnt"], "TrainConfig.reward"),
        (["--algo", "ppo"], "TrainConfig.algo"),
        (["--demos", "-5"], "TrainConfig.demos"),
        (
            ["--entropy-k", "100", "--buffer-capacity", "50", "--batch-size", "20"],
            "TrainConfig.entropy_k",
        ),
        (["--reward", "entropy", "--entropy-k", "300"], "TrainConfig.entropy_k"),
        (
            ["--reward", "entropy", "--exploration-episodes", "0"],
            "TrainConfig.exploration_episodes",
        ),
        (["--temporary-episodes", "4000"], "TrainConfig.temporary_episodes"),
        (["--reward", "entropy", "--episodes", "5000"], "TrainConfig.episodes"),
        (["--updates-per-step", "-1"], "TrainConfig.updates_per_step"),
        (["--gamma", "1.5"], "SACConfig.gamma"),
        (["--lr", "0"], "SACConfig.actor_lr"),
        (["--encoder", "cnn"], "SACConfig.encoder"),
        (["--demos-from", "/nonexistent/store"], "TrainConfig.demos_from"),
        (["--resume", "/nonexistent/run"], "--resume"),
    ],
)
def test_bad_config_exits_2_naming_the_field(argv, field, tmp_path, capsys):
    code = main(["train", "--out", str(tmp_path / "run"), *argv])
    err = capsys.readouterr().err
    assert code == 2
    assert field in err and err.startswith("fapl train: error:")
    assert not (tmp_path / "run").exists()  # nothing ran


def test_argparse_type_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", "--episodes", "many"])
    assert exc.value.code == 2
    assert "--episodes" in capsys.readouterr().err


def test_help_does_not_import_torch():
    code = "import sys, fapl.cli; fapl.cli.build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_tiny_run_and_resume_through_the_cli(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "--algo", "sac", "--reward", "handcrafted", "--episodes", "2", "--seed", "3"]
    assert main([*argv, "--out", str(out), *TINY]) == 0
    printed = capsys.readouterr().out
    assert "trained 2 episodes" in printed or "trained 3 episodes" in printed
    cfg = TrainConfig.from_dict(json.loads((out / "config.json").read_text()))
    assert (cfg.seed, cfg.humans, cfg.demos, cfg.sac.hidden_sizes) == (3, 2, 1, (16, 16))
    assert (out / "checkpoint" / "meta.json").is_file() and (out / "summary.json").is_file()
    # a second run into the same directory is refused; changing the seed on resume too
    assert main([*argv, "--out", str(out), *TINY]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert main(["train", "--resume", str(out), "--seed", "4"]) == 2
    assert "TrainConfig.seed cannot change" in capsys.readouterr().err
    resume = ["train", "--resume", str(out), "--episodes", "4", "--no-progress"]
    assert main([*resume, "--checkpoint-minutes", "0.5", "--progress-every", "5"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] >= 4
    keys = {k for _, k, _ in read_metrics(out)}
    assert {"charts/episodic_return", "charts/eval_success_rate", "charts/success_rate"} <= keys


def _train_parser():
    import argparse

    from trainer.cli import register

    sub = argparse.ArgumentParser(prog="fapl").add_subparsers()
    register(sub)
    return sub.choices["train"]


def test_every_flag_shows_its_dataclass_default_and_parses_it_back(capsys):
    import dataclasses

    from trainer.cli import _flag_fields, build_config
    from trainer.flags import default_of, flag_of, option, show

    parser = _train_parser()
    by_dest = {a.dest: a for a in parser._actions}
    # every scalar TrainConfig field is an option; the nested configs are not
    flags = {f.name for f in dataclasses.fields(TrainConfig) if flag_of(f) is not None}
    assert flags == {f.name for f in dataclasses.fields(TrainConfig)} - {"sac", "expert"}
    # no option given: exactly the dataclass defaults
    assert build_config(parser.parse_args([])) == (TrainConfig(), False)
    with pytest.raises(SystemExit):
        parser.parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    defaults = TrainConfig()
    checked = 0
    for f, default in _flag_fields():
        fl = flag_of(f)
        action = by_dest[f.name]
        assert action.option_strings == [option(f)], f.name
        assert action.default is None, f.name  # unset: the config's (or the saved run's) value
        if isinstance(default, bool):  # a switch: --no-X turns off what is on by default
            assert option(f) == ("--no-" if default else "--") + f.name.replace("_", "-")
            assert getattr(parser.parse_args([option(f)]), f.name) is not default, f.name
            if default:  # (--wait-for-rounds needs --rater service: its test is its own)
                assert build_config(parser.parse_args([option(f)]))[0] == dataclasses.replace(
                    defaults, **{f.name: False}
                )
            continue
        if fl.default is not None:  # a default the config resolves (--episodes) is described
            assert default_of(f) is None and f"({fl.default})" in action.help, f.name
            continue
        if default is None:  # --service-url etc.: no default
            assert "(" not in action.help.removeprefix(fl.help), f.name
            continue
        shown = f"({show(default)})"
        assert action.help.endswith(shown), (f.name, action.help)
        assert f"{option(f)} {action.metavar or f.name.upper()} {action.help}" in text, f.name
        # the default as shown, given back, is the default
        cfg, _ = build_config(parser.parse_args([option(f), show(default)]))
        assert cfg == defaults, (f.name, show(default))
        checked += 1
    assert checked > 40


def test_a_sac_option_keeps_the_other_sac_defaults_shown():
    cfg, _ = build_config_of(["--gamma", "0.95", "--lr", "1e-3"])
    sac = TrainConfig().sac
    assert (cfg.sac.gamma, cfg.sac.tau, cfg.sac.init_alpha) == (0.95, sac.tau, sac.init_alpha)
    assert cfg.sac.actor_lr == cfg.sac.critic_lr == cfg.sac.alpha_lr == 1e-3


def build_config_of(argv):
    from trainer.cli import build_config

    return build_config(_train_parser().parse_args(argv))


def test_help_names_what_may_change_on_resume(capsys):
    from trainer.cli import _option
    from trainer.config import RESUMABLE_FIELDS

    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = capsys.readouterr().out
    section = " ".join(text.split("stopping and resuming:")[1].split("progress:")[0].split())
    assert "exits with code 130 (SIGINT) / 143 (SIGTERM)" in section
    assert "--resume DIR" in section
    for name in RESUMABLE_FIELDS - {"out"}:
        assert _option(name) in section, name
        assert _option(name) in text.split("stopping and resuming:")[0], name  # a real option


def test_docs_name_every_config_field_and_metric_key():
    import dataclasses
    import re
    from pathlib import Path

    from trainer.sac import METRIC_KEYS

    root = Path(__file__).resolve().parents[2]
    doc = (root / "docs" / "trainer.md").read_text()
    for f in dataclasses.fields(TrainConfig):
        assert f"`{f.name}`" in doc, f"docs/trainer.md does not describe TrainConfig.{f.name}"
    # the table's default column is the dataclass default as repr() writes it (a None
    # resolved later may say to what in parentheses: "None (10,000 / ...)")
    rows = dict(re.findall(r"^\| `([a-z_0-9]+)` \| `([^`]*)`", doc, re.M))
    for f in dataclasses.fields(TrainConfig):
        if f.name in rows and f.default is not dataclasses.MISSING:
            shown = rows[f.name].split(" (")[0] if f.default is None else rows[f.name]
            assert shown == repr(f.default), f"docs/trainer.md: {f.name} defaults to {f.default!r}"
    sources = (root / "trainer" / "train.py").read_text() + (
        root / "trainer" / "hybrid.py"
    ).read_text()
    keys = set(re.findall(r'"((?:charts|losses)/[a-z_A-Z0-9]+)"', sources)) | set(METRIC_KEYS)
    documented = set(re.findall(r"`((?:charts|losses)/[a-z_A-Z0-9]+)`", doc))
    # table rows may group keys: "`charts/episodic_success`, `_collision`" -> expand suffixes
    for prefix, suffixes in re.findall(
        r"`((?:charts|losses)/[a-z_]+?)_[a-z]+`((?:, `_[a-z]+`)+)", doc
    ):
        documented |= {prefix + s for s in re.findall(r"`(_[a-z]+)`", suffixes)}
    assert keys <= documented, f"undocumented metric keys: {sorted(keys - documented)}"


# A run of 16 episodes (a few seconds of training), progress on: stderr is a pipe here, so
# it prints phase and summary lines (one per update with --progress-every 0).
SIGNAL_RUN = [
    "train", "--episodes", "16", "--seed", "1", "--humans", "2", "--num-envs", "2",
    "--demos", "1", "--learning-starts", "32", "--batch-size", "16",
    "--buffer-capacity", "3000", "--updates-per-step", "0.1", "--eval-every", "6",
    "--first-eval-at", "4", "--eval-episodes", "2", "--hidden-sizes", "16,16",
    "--no-tensorboard", "--log-every", "5", "--progress-every", "0",
]  # fmt: skip
FAPL = str(Path(sys.executable).with_name("fapl"))


def _tensors(state, prefix=""):
    """Every tensor of a nested state dict, by path."""
    if isinstance(state, torch.Tensor):
        return {prefix: state}
    if isinstance(state, dict):
        out = {}
        for k, v in state.items():
            out.update(_tensors(v, f"{prefix}/{k}"))
        return out
    return {}


def test_ctrl_c_writes_a_checkpoint_and_resume_gives_the_uninterrupted_run(tmp_path):
    whole, split = tmp_path / "whole", tmp_path / "split"
    done = subprocess.run(
        [FAPL, *SIGNAL_RUN, "--out", str(whole)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr

    proc = subprocess.Popen(
        [FAPL, *SIGNAL_RUN, "--out", str(split)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_sigint,
    )
    lines: queue.Queue = queue.Queue()
    reader = threading.Thread(target=lambda: [lines.put(x) for x in proc.stderr], daemon=True)
    reader.start()
    seen: list[str] = []
    deadline = time.monotonic() + 120
    try:
        # training has begun: the phase line, then a first summary line of finished episodes
        while not (
            any(x.startswith("training:") for x in seen) and seen[-1].startswith("episodes ")
        ):
            assert proc.poll() is None, "".join(seen)
            seen.append(lines.get(timeout=max(deadline - time.monotonic(), 0.1)))
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=120)
    finally:
        proc.kill()
    reader.join(timeout=10)
    while not lines.empty():
        seen.append(lines.get())
    err = "".join(seen)
    assert code == 130, err
    assert "SIGINT: writing a checkpoint at the end of this step" in err
    saved = json.loads((split / "checkpoint" / "meta.json").read_text())["counters"]
    assert 0 < saved["episodes"] < 16  # stopped mid-run
    assert not (split / "summary.json").exists()
    assert (
        f"stopped by SIGINT at episode {saved['episodes']}/16 (transition "
        f"{saved['global_step']}); checkpoint in {split / 'checkpoint'}\n"
    ) in err
    (command,) = [x for x in seen if x.startswith("continue with: ")]
    argv = shlex.split(command.removeprefix("continue with: "))
    assert argv == [FAPL, "train", "--resume", str(split)]

    resumed = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stderr
    assert f"resumed {split} at episode {saved['episodes']}/16" in resumed.stderr
    a = _tensors(torch.load(whole / "checkpoint" / "agent.pt", weights_only=False))
    b = _tensors(torch.load(split / "checkpoint" / "agent.pt", weights_only=False))
    assert a.keys() == b.keys() and len(a) > 20
    for name in a:
        assert torch.equal(a[name], b[name]), name

    def rows(run):
        return [(s, k, repr(v)) for s, k, v in read_metrics(run) if k not in WALL_CLOCK_KEYS]

    assert rows(whole) == rows(split)
    assert json.loads((whole / "summary.json").read_text()) == json.loads(
        (split / "summary.json").read_text()
    )


def test_a_partial_sac_table_fills_in_train_configs_sac_defaults():
    # a job's config may give a few SAC fields; the rest are fapl train's (tau 0.02,
    # init_alpha 1e-3), not SACConfig's own (0.005, 0.1)
    cfg = TrainConfig.from_dict({"sac": {"hidden_sizes": [64, 64], "actor_lr": 1e-3}})
    assert cfg.sac.hidden_sizes == (64, 64) and cfg.sac.actor_lr == 1e-3
    default = TrainConfig().sac
    assert (cfg.sac.tau, cfg.sac.init_alpha) == (default.tau, default.init_alpha)
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
