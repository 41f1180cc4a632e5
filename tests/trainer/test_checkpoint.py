"""Checkpoint and resume: a resumed run equals an uninterrupted one, bit for bit."""

from __future__ import annotations

import json
import os
import shutil
import signal

import numpy as np
import pytest
import torch
from tiny import tiny_config

from trainer.checkpoint import Checkpoint, has_checkpoint, load_checkpoint, save_checkpoint
from trainer.config import TrainConfig
from trainer.logging import WALL_CLOCK_KEYS, MetricLogger, read_metrics
from trainer.train import TrainingInterrupted, _eval_due, train


def tiny(tmp_path, name, **kw) -> TrainConfig:
    base = dict(
        episodes=6,
        demos=2,
        random_steps=40,
        buffer_capacity=4000,
        eval_every=3,
        first_eval_at=2,
        eval_episodes=3,
        checkpoint_minutes=0,
        log_every=10,
    )
    return tiny_config(tmp_path / name, **{**base, **kw})


def reproducible_rows(run_dir):
    # repr: exact, and NaN (no success yet) compares equal to NaN
    return [(s, k, repr(v)) for s, k, v in read_metrics(run_dir) if k not in WALL_CLOCK_KEYS]


def assert_same_state(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    for key in ("encoder", "target_encoder", "actor", "critic", "target_critic"):
        assert sa[key].keys() == sb[key].keys()
        for name in sa[key]:
            assert torch.equal(sa[key][name], sb[key][name]), f"{key}.{name}"
    assert torch.equal(sa["log_alpha"], sb["log_alpha"])
    assert torch.equal(sa["update_generator"], sb["update_generator"])
    assert torch.equal(sa["act_generator"], sb["act_generator"])
    assert sa["num_updates"] == sb["num_updates"]
    for (ka, va), (kb, vb) in zip(
        sa["optimizer"]["state"].items(), sb["optimizer"]["state"].items(), strict=True
    ):
        assert ka == kb
        for k in va:
            assert torch.equal(va[k], vb[k])


def same_buffers(dir_a, dir_b):
    a, b = load_checkpoint(dir_a).buffers, load_checkpoint(dir_b).buffers
    assert a.keys() == b.keys()
    for name in a:
        for col in a[name]:
            np.testing.assert_array_equal(a[name][col], b[name][col], err_msg=f"{name}.{col}")


@pytest.mark.parametrize("reward", ["handcrafted", "entropy"])
def test_resume_equals_uninterrupted_run(tmp_path, reward):
    extra = {"exploration_episodes": 10, "temporary_episodes": 2} if reward == "entropy" else {}
    whole = train(tiny(tmp_path, "whole", reward=reward, **extra))
    first = train(tiny(tmp_path, "split", reward=reward, episodes=3, **extra))
    assert first.episodes < whole.episodes
    rest = train(tiny(tmp_path, "split", reward=reward, **extra), resume=True)
    assert (rest.episodes, rest.global_step, rest.num_updates) == (
        whole.episodes,
        whole.global_step,
        whole.num_updates,
    )
    assert whole.num_updates > 50
    assert_same_state(whole.agent, rest.agent)
    same_buffers(tmp_path / "whole", tmp_path / "split")
    rows_whole = reproducible_rows(tmp_path / "whole")
    assert rows_whole == reproducible_rows(tmp_path / "split")
    keys = {k for _, k, _ in rows_whole}
    assert {"charts/episodic_return", "charts/eval_success_rate", "losses/qf_loss"} <= keys
    assert json.dumps(whole.final_eval) == json.dumps(rest.final_eval)
    assert whole.best_eval is not None
    assert json.dumps(whole.best_eval) == json.dumps(rest.best_eval)
    assert_same_state(whole.best_agent(), rest.best_agent())


def test_resume_after_a_crash_from_a_periodic_checkpoint(tmp_path, monkeypatch):
    whole = train(tiny(tmp_path, "whole", episodes=7, checkpoint_every=2))
    real = MetricLogger.log_dict

    def crash_at_episode_5(self, metrics, step):
        real(self, metrics, step)
        if metrics.get("charts/episodes") == 5:
            raise KeyboardInterrupt("simulated crash")

    monkeypatch.setattr(MetricLogger, "log_dict", crash_at_episode_5)
    with pytest.raises(KeyboardInterrupt):
        train(tiny(tmp_path, "crash", episodes=7, checkpoint_every=2))
    monkeypatch.setattr(MetricLogger, "log_dict", real)
    saved = json.loads((tmp_path / "crash/checkpoint/meta.json").read_text())["counters"]
    assert 2 <= saved["episodes"] < 5  # the periodic checkpoint before the crash
    rest = train(tiny(tmp_path, "crash", episodes=7, checkpoint_every=2), resume=True)
    assert_same_state(whole.agent, rest.agent)
    assert reproducible_rows(tmp_path / "whole") == reproducible_rows(tmp_path / "crash")


@pytest.mark.parametrize("reward", ["handcrafted", "entropy"])
def test_resume_after_the_buffers_wrapped(tmp_path, reward):
    """EB (and B) smaller than the run: resumed rows must sit where they were stored."""
    extra = {"exploration_episodes": 10, "temporary_episodes": 2} if reward == "entropy" else {}
    kw = dict(reward=reward, buffer_capacity=200, **extra)
    whole = train(tiny(tmp_path, "whole", **kw))
    train(tiny(tmp_path, "split", episodes=3, **kw))
    saved = load_checkpoint(tmp_path / "split").buffers
    wrapped = ["EB", "B"] if reward == "entropy" else ["EB"]
    for name in wrapped:  # full, and its oldest row is not row 0
        assert saved[name]["full"] and saved[name]["pos"] != 0, name
    rest = train(tiny(tmp_path, "split", **kw), resume=True)
    assert_same_state(whole.agent, rest.agent)
    same_buffers(tmp_path / "whole", tmp_path / "split")
    assert reproducible_rows(tmp_path / "whole") == reproducible_rows(tmp_path / "split")


def test_time_based_checkpoints_resume_to_the_same_run(tmp_path, monkeypatch):
    """A checkpoint whenever the clock says (here a fake clock: 2 s per reading, one a
    minute, so at steps no episode count picks); a crash resumes from the latest one to
    the uninterrupted run, which took none."""
    import trainer.train

    whole = train(tiny(tmp_path, "whole", episodes=7))
    now = [0.0]

    def clock():
        now[0] += 2.0
        return now[0]

    monkeypatch.setattr(trainer.train, "_clock", clock)
    kw = dict(episodes=7, checkpoint_every=0, checkpoint_minutes=1.0)
    real = MetricLogger.log_dict
    written = []
    real_save = trainer.train.save_checkpoint

    def save(run, ckpt):
        written.append(ckpt.counters["global_step"])
        return real_save(run, ckpt)

    monkeypatch.setattr(trainer.train, "save_checkpoint", save)

    def crash_at_episode_5(self, metrics, step):
        real(self, metrics, step)
        if metrics.get("charts/episodes") == 5:
            raise RuntimeError("simulated crash")

    monkeypatch.setattr(MetricLogger, "log_dict", crash_at_episode_5)
    with pytest.raises(RuntimeError, match="simulated crash"):
        train(tiny(tmp_path, "crash", **kw))
    monkeypatch.setattr(MetricLogger, "log_dict", real)
    saved = json.loads((tmp_path / "crash/checkpoint/meta.json").read_text())["counters"]
    assert len(written) >= 3 and saved["global_step"] == written[-1]
    assert saved["episodes"] < 5
    # checkpoint_minutes is not part of the trajectory: it may change on resume
    rest = train(tiny(tmp_path, "crash", **dict(kw, checkpoint_minutes=0)), resume=True)
    assert_same_state(whole.agent, rest.agent)
    assert reproducible_rows(tmp_path / "whole") == reproducible_rows(tmp_path / "crash")
    assert json.dumps(whole.final_eval) == json.dumps(rest.final_eval)


def test_sigterm_checkpoints_at_the_end_of_the_step_and_resumes(tmp_path, monkeypatch):
    whole = train(tiny(tmp_path, "whole", episodes=7))
    real = MetricLogger.log_dict
    sent = []

    def sigterm_at_episode_4(self, metrics, step):
        real(self, metrics, step)
        if metrics.get("charts/episodes") == 4:
            sent.append(step)
            os.kill(os.getpid(), signal.SIGTERM)  # the handler only sets a flag

    before = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(MetricLogger, "log_dict", sigterm_at_episode_4)
    with pytest.raises(TrainingInterrupted) as stopped:
        train(tiny(tmp_path, "stopped", episodes=7))
    monkeypatch.setattr(MetricLogger, "log_dict", real)
    assert signal.getsignal(signal.SIGTERM) is before  # handlers restored
    assert stopped.value.signum == signal.SIGTERM
    assert stopped.value.checkpoint == tmp_path / "stopped" / "checkpoint"
    saved = json.loads((tmp_path / "stopped/checkpoint/meta.json").read_text())["counters"]
    # written at the end of the step in which the signal came, not at once, not later
    assert saved["episodes"] >= 4 and saved["global_step"] == sent[0]
    assert not (tmp_path / "stopped" / "summary.json").exists()
    rest = train(tiny(tmp_path, "stopped", episodes=7), resume=True)
    assert_same_state(whole.agent, rest.agent)
    same_buffers(tmp_path / "whole", tmp_path / "stopped")
    assert reproducible_rows(tmp_path / "whole") == reproducible_rows(tmp_path / "stopped")
    assert json.dumps(whole.best_eval) == json.dumps(rest.best_eval)


def test_a_second_signal_stops_at_once_without_a_checkpoint(tmp_path, monkeypatch):
    real = MetricLogger.log_dict

    def two_sigterms(self, metrics, step):
        real(self, metrics, step)
        if metrics.get("charts/episodes") == 2:
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGTERM)  # raises here, inside the step

    monkeypatch.setattr(MetricLogger, "log_dict", two_sigterms)
    with pytest.raises(TrainingInterrupted) as stopped:
        train(tiny(tmp_path, "run"))
    assert stopped.value.signum == signal.SIGTERM and stopped.value.checkpoint is None
    assert not has_checkpoint(tmp_path / "run")


@pytest.mark.parametrize(
    "first, every, before, after, due",
    [
        (100, 500, 98, 99, False),
        (100, 500, 99, 100, True),
        (100, 500, 97, 102, True),  # one step finished several episodes
        (100, 500, 100, 101, False),
        (100, 500, 499, 500, True),
        (0, 500, 99, 100, False),
        (100, 0, 99, 100, False),  # eval_every 0: never
        (700, 500, 699, 700, True),
    ],
)
def test_evaluations_are_scheduled_in_episodes(tmp_path, first, every, before, after, due):
    cfg = tiny(tmp_path, "x", first_eval_at=first, eval_every=every)
    assert _eval_due(cfg, before, after) is due


def test_resume_refuses_a_changed_config(tmp_path):
    train(tiny(tmp_path, "run", episodes=2, eval_every=0))
    with pytest.raises(ValueError, match="TrainConfig.seed cannot change"):
        train(tiny(tmp_path, "run", episodes=4, seed=1, eval_every=0), resume=True)
    with pytest.raises(ValueError, match="already holds a run"):
        train(tiny(tmp_path, "run", episodes=4, eval_every=0))
    with pytest.raises(ValueError, match="no checkpoint"):
        train(tiny(tmp_path, "nothing", episodes=4), resume=True)


def test_checkpoint_files_are_replaced_atomically(tmp_path):
    run = tmp_path / "run"
    run.mkdir()

    def ckpt(n):
        return Checkpoint(
            config={"n": n},
            agent={"w": torch.full((2,), float(n))},
            buffers={"EB": {"obs": np.full((3, 2), n, np.float32), "capacity": 10, "name": "EB"}},
            state={"loop": {"n": n}, "rng": np.random.default_rng(n)},
            logger={"csv_offset": n, "step": n},
            counters={"episodes": n},
        )

    save_checkpoint(run, ckpt(1))
    save_checkpoint(run, ckpt(2))
    got = load_checkpoint(run)
    assert got.config == {"n": 2} and got.counters == {"episodes": 2}
    assert got.buffers["EB"]["capacity"] == 10 and got.buffers["EB"]["name"] == "EB"
    np.testing.assert_array_equal(got.buffers["EB"]["obs"], np.full((3, 2), 2, np.float32))
    assert got.state["rng"].random() == np.random.default_rng(2).random()
    assert not (run / "checkpoint.tmp").exists() and not (run / "checkpoint.old").exists()
    # a crash between the two renames leaves only checkpoint.old: it is still found
    (run / "checkpoint").rename(run / "checkpoint.old")
    assert has_checkpoint(run) and load_checkpoint(run).config == {"n": 2}
    shutil.rmtree(run / "checkpoint.old")
    assert not has_checkpoint(run)
    with pytest.raises(ValueError, match="no checkpoint"):
        load_checkpoint(run)


def test_logger_resume_truncates_rows_after_the_checkpoint(tmp_path):
    with MetricLogger(tmp_path, tensorboard=False) as lg:
        lg.log("charts/a", 1.0, 1)
        state = lg.state(1)
        lg.log("charts/a", 2.0, 2)
    with MetricLogger(tmp_path, tensorboard=False, resume_from=state) as lg:
        lg.log("losses/b", 0.1, 2)
    assert read_metrics(tmp_path) == [(1, "charts/a", 1.0), (2, "losses/b", 0.1)]
    with pytest.raises(ValueError, match="namespace"):
        MetricLogger(tmp_path / "x", tensorboard=False).log("eval_success", 1.0, 0)


def test_tensorboard_events_and_progress_bar(tmp_path, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from trainer.logging import ProgressBar

    with MetricLogger(tmp_path) as lg:
        lg.log_dict({"charts/episodic_return": 0.5, "losses/qf_loss": 0.25}, 7)
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    assert set(acc.Tags()["scalars"]) == {"charts/episodic_return", "losses/qf_loss"}
    (event,) = acc.Scalars("losses/qf_loss")
    assert (event.step, event.value) == (7, 0.25)
    bar = ProgressBar(10, enabled=True, mode="bar")  # as on a terminal
    bar.update(3, success=0.5, eval_success=0.25)
    bar.close()
    err = capsys.readouterr().err
    assert "3/10" in err and "success=0.50" in err and "eval_success=0.25" in err


def test_progress_without_a_terminal_prints_summary_lines(capsys):
    from trainer.logging import ProgressBar

    now = [1000.0]
    bar = ProgressBar(2000, 20, enabled=True, interval=30, clock=lambda: now[0])
    assert bar.mode == "lines"  # capsys' stderr is no tty
    bar.announce("training: from transition 0")
    now[0] += 10
    bar.update(40, success=0.5)  # 10 s: no line yet
    now[0] += 82
    bar.update(60, success=0.41, eval_success=0.35)  # 92 s: a line
    now[0] += 5
    bar.update(1)  # 5 s after the last line: none
    bar.close()  # a last line with what came since
    err = capsys.readouterr().err
    assert "\r" not in err
    assert err.splitlines() == [
        "training: from transition 0",
        # 100 episodes in 92 s: 1880 to go take 1730 s
        "episodes 120/2000  success 0.41 (last 100)  eval 0.35  eps/s 1.09  elapsed 0:01:32  "
        "eta 0:28:50",
        "episodes 121/2000  success 0.41 (last 100)  eval 0.35  eps/s 1.04  elapsed 0:01:37  "
        "eta 0:30:05",
    ]
    # the rate is the recent one: over the last 10 lines (10 episodes per 30 s), not since
    # the start
    bar = ProgressBar(2000, 0, enabled=True, interval=30, clock=lambda: now[0])
    bar.update(500)
    for _ in range(bar.RATE_LINES + 2):
        now[0] += 30
        bar.update(10)
    assert capsys.readouterr().err.splitlines()[-1] == (
        "episodes 620/2000  eps/s 0.33  elapsed 0:06:00  eta 1:09:00"
    )
    quiet = ProgressBar(10, enabled=False)
    quiet.announce("nothing")
    quiet.update(3)
    quiet.close()
    assert capsys.readouterr().err == ""


def test_a_run_without_a_terminal_announces_its_phases(tmp_path, capsys):
    out = tmp_path / "run"
    cfg = tiny(tmp_path, "run", progress=True, progress_every=0, eval_every=100, first_eval_at=2)
    train(cfg)
    err = capsys.readouterr().err
    assert "\r" not in err  # no tqdm bar
    lines = err.splitlines()

    def first(prefix):
        return next(i for i, line in enumerate(lines) if line.startswith(prefix))

    assert lines[first("demonstrations: generating 2 episodes")].endswith("...")
    assert "transitions in EB" in lines[first("demonstrations: 2 episodes")]
    assert first("demonstrations: 2 episodes") < first("warm-up:") < first("training:")
    assert "the first 40 transitions" in lines[first("warm-up:")]
    summaries = [line for line in lines if line.startswith("episodes ")]
    assert summaries and summaries[-1].startswith("episodes 6/6  success ")
    assert all("eps/s" in line and "elapsed" in line for line in summaries)
    # evaluations: the early one (episode 2, not at 100) and the end-of-run one
    results = [line for line in lines if line.startswith("evaluation at") and "success" in line]
    evals = [(s, v) for s, k, v in read_metrics(out) if k == "charts/eval_success_rate"]
    assert len(results) == len(evals) == 2
    assert sum(line.endswith("test cases from case 0 ...") for line in lines) == 2
    early = int(results[0].split()[3].rstrip(":"))
    assert 2 <= early < 6
    assert first("training:") < lines.index(results[0])
    assert any(line.startswith("checkpoint: episode 6 -> ") for line in lines)
