"""The FAPL and APL loops (Algorithm 3) end to end on tiny budgets, their resume, their config."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_checkpoint import assert_same_state, reproducible_rows, same_buffers
from tiny import tiny_config

from trainer.buffers import Source
from trainer.checkpoint import load_checkpoint
from trainer.config import TrainConfig
from trainer.logging import read_metrics
from trainer.preference.loop import PreferenceReward
from trainer.preference.segments import input_rows
from trainer.train import load_agent, snapshot_path, train


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def tiny(tmp_path, name, algo, **kw) -> TrainConfig:
    base = dict(
        algo=algo,
        episodes=14,
        random_steps=40,
        buffer_capacity=4000,
        eval_every=0,
        checkpoint_minutes=0,
        log_every=10,
        labels=30,
        labels_per_round=10,
        round_every=150,
        segment_length=10,
        segment_pool=50,
        reward_hidden=32,
        reward_epochs=10,
        heldout_segments=3,
    )
    if algo == "fapl":
        base.update(exploration_episodes=6, temporary_episodes=2, demos=2)
    return tiny_config(tmp_path / name, **{**base, **kw})


def _rounds(run_dir) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    for _, key, value in read_metrics(run_dir):
        if key.startswith("charts/pref_"):
            out.setdefault(key, []).append(value)
    return out


def _reward(run_dir) -> PreferenceReward:
    ckpt = load_checkpoint(run_dir)
    cfg = TrainConfig.from_saved(ckpt.config)
    from trainer.obs import ObsSpec

    r = PreferenceReward(cfg, ObsSpec(cfg.humans), math.pi / 2)
    r.load_state_dict(ckpt.state["reward"])
    return r


def _model_inputs(cfg: TrainConfig, eb: dict, rows: np.ndarray) -> np.ndarray:
    """The reward model's input of buffer rows: what ``reward_inputs`` reads, then the action."""
    ev = [eb[k][rows] for k in ("collision", "goal", "min_distance")]
    x = input_rows(cfg.reward_inputs, eb["obs"][rows], eb["actions"][rows], *ev)
    return np.concatenate([x, eb["actions"][rows]], axis=1)


def test_a_tiny_fapl_run_explores_then_learns_the_reward_from_labels(tmp_path):
    cfg = tiny(tmp_path, "fapl", "fapl")
    result = train(cfg)
    rounds = _rounds(cfg.out)
    assert rounds["charts/pref_labels"] == [10, 20, 30]  # until the budget M is used
    for key in ("pref_spearman", "pref_collision_auc", "pref_accuracy", "pref_relabel_s"):
        assert len(rounds[f"charts/{key}"]) == 3, key
    assert all(-1 <= v <= 1 for v in rounds["charts/pref_spearman"])
    buffers = load_checkpoint(cfg.out).buffers
    eb, b = buffers["EB"], buffers["B"]
    assert len(b["obs"]) == 0  # B moved into EB at the end of exploration
    sources = set(np.unique(eb["source"]).tolist())
    assert {Source.EXPERT, Source.TEMPORARY, Source.EXPLORATION, Source.POLICY} <= sources
    assert eb["has_reward"].all()  # demonstrations and exploration rows relabelled
    reward = _reward(cfg.out)
    assert reward.phase == "learn" and reward.labels_used == 30 and reward.rounds == 3
    assert reward.source.cursor == len(reward.judgements) == 30
    # every row holds the learnt reward of the final model (relabelled or labelled on arrival)
    every = np.arange(len(eb["obs"]))
    expect = reward.model.predict(_model_inputs(cfg, eb, every)[:, :-2], eb["actions"])
    np.testing.assert_allclose(eb["rewards"], expect, atol=1e-5)
    # the labelled segments' inputs are the buffer rows of their episode
    seg_id = reward.lab_ids[0]
    episode, start = (int(x) for x in seg_id[2:].split("."))
    rows = np.flatnonzero(eb["episode"] == episode)
    rows = rows[np.argsort(eb["step"][rows])][start : start + cfg.segment_length]
    np.testing.assert_array_equal(reward.lab_feats[0], _model_inputs(cfg, eb, rows))
    # the demonstrations' segments stay candidates, their inputs the demonstrations' rows
    assert reward.recorder.fixed
    for seg in reward.recorder.fixed:
        episode, start = (int(x) for x in seg.segment_id[2:].split("."))
        rows = np.flatnonzero(eb["episode"] == episode)
        assert (eb["source"][rows] == Source.EXPERT).all()
        rows = rows[np.argsort(eb["step"][rows])][start : start + cfg.segment_length]
        np.testing.assert_array_equal(seg.features, _model_inputs(cfg, eb, rows))
    assert result.num_updates > 0
    import json

    summary = json.loads((tmp_path / "fapl" / "summary.json").read_text())["preference"]
    assert (summary["labels_used"], summary["rounds"]) == (30, 3)
    assert summary["last_round"]["pref_spearman"] == rounds["charts/pref_spearman"][-1]


def test_a_tiny_apl_run_starts_from_a_random_policy_and_waits_for_the_first_fit(tmp_path):
    cfg = tiny(tmp_path, "apl", "apl")
    result = train(cfg)
    rounds = _rounds(cfg.out)
    assert rounds["charts/pref_labels"] == [10, 20, 30]
    eb = load_checkpoint(cfg.out).buffers["EB"]
    assert set(np.unique(eb["source"]).tolist()) == {Source.POLICY}
    assert eb["has_reward"].all()
    steps = [s for s, k, _ in read_metrics(cfg.out) if k == "charts/pref_labels"]
    first_loss = min(s for s, k, _ in read_metrics(cfg.out) if k.startswith("losses/"))
    assert steps[0] >= cfg.learning_starts and first_loss >= steps[0]  # no SAC before a fit
    assert result.num_updates > 0


def _snapshot(run_dir, milestone):
    return torch.load(snapshot_path(run_dir, milestone), map_location="cpu", weights_only=False)


def _same_tensors(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and torch.equal(a, b)
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same_tensors(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_same_tensors(x, y) for x, y in zip(a, b, strict=True))
    return a == b


# Rounds ask 10 labels each (10, 20, 30): milestone 5 is the policy just before round 1
# (FAPL's, pre-trained without labels), 10 the one just before round 2, 25 the one just
# before round 3 (trained on 20 labels), 30 the one at the end of the run.
MILESTONES = (5, 10, 25, 30)


def _same_run(tmp_path, whole, rest) -> tuple[PreferenceReward, PreferenceReward]:
    """Assert run directories ``whole`` and ``split`` (resumed: ``rest``) hold the same run:
    counts, agent, buffers, rows and reward model; their preference states."""
    assert (rest.episodes, rest.global_step, rest.num_updates) == (
        whole.episodes,
        whole.global_step,
        whole.num_updates,
    )
    assert_same_state(whole.agent, rest.agent)
    same_buffers(tmp_path / "whole", tmp_path / "split")
    assert reproducible_rows(tmp_path / "whole") == reproducible_rows(tmp_path / "split")
    a, b = _reward(tmp_path / "whole"), _reward(tmp_path / "split")
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, b.model.state_dict()[k]), k
    return a, b


def test_fapl_resume_equals_the_uninterrupted_run(tmp_path):
    whole = train(tiny(tmp_path, "whole", "fapl", snapshot_labels=MILESTONES))
    first = train(tiny(tmp_path, "split", "fapl", episodes=7, snapshot_labels=MILESTONES))
    assert first.episodes < whole.episodes
    mid = _reward(tmp_path / "split")
    assert mid.phase == "learn" and 0 < mid.labels_used < 30  # stopped between rounds
    assert any(mid.recorder.steps)  # with episodes in progress
    paths = {m: snapshot_path(tmp_path / "split", m) for m in MILESTONES}
    taken_before = {m: p.stat().st_mtime_ns for m, p in paths.items() if p.exists()}
    assert 0 < len(taken_before) < len(MILESTONES)  # some taken before the stop, some after
    rest = train(tiny(tmp_path, "split", "fapl", snapshot_labels=MILESTONES), resume=True)
    a, b = _same_run(tmp_path, whole, rest)
    assert a.judgements == b.judgements and a.pairs == b.pairs
    # the snapshots: taken once each (not again on resume), the same as the whole run's
    for m, mtime in taken_before.items():
        assert paths[m].stat().st_mtime_ns == mtime, m
    import json

    summaries = [
        json.loads((tmp_path / d / "summary.json").read_text()) for d in ("whole", "split")
    ]
    assert summaries[0]["preference"]["snapshots"] == summaries[1]["preference"]["snapshots"]
    for m in MILESTONES:
        assert _same_tensors(_snapshot(tmp_path / "whole", m), _snapshot(tmp_path / "split", m))


def test_apl_resume_equals_the_uninterrupted_run(tmp_path):
    whole = train(tiny(tmp_path, "whole", "apl"))
    train(tiny(tmp_path, "split", "apl", episodes=3))  # after round 1 of 3 (step 336)
    mid = _reward(tmp_path / "split")
    assert mid.fitted and 0 < mid.labels_used < 30  # stopped between rounds, after a fit
    rest = train(tiny(tmp_path, "split", "apl"), resume=True)
    a, b = _same_run(tmp_path, whole, rest)
    assert a.judgements == b.judgements and a.pairs == b.pairs and a.prefs == b.prefs
    # the relabel share counts the first process's wall time too
    assert b.wall_before > mid.wall_before > 0


def test_a_snapshot_is_the_policy_of_the_last_step_within_its_milestone(tmp_path):
    cfg = tiny(tmp_path, "run", "fapl", snapshot_labels=MILESTONES)
    result = train(cfg)
    rounds = [(s, v) for s, k, v in read_metrics(cfg.out) if k == "charts/pref_labels"]
    assert [v for _, v in rounds] == [10, 20, 30]
    shots = {m: _snapshot(cfg.out, m) for m in MILESTONES}
    # taken at the step of the round that asked past the milestone, with the labels before it
    assert (shots[5]["labels"], shots[5]["global_step"]) == (0, rounds[0][0])
    assert (shots[10]["labels"], shots[10]["global_step"]) == (10, rounds[1][0])
    assert (shots[25]["labels"], shots[25]["global_step"]) == (20, rounds[2][0])
    assert (shots[30]["labels"], shots[30]["global_step"]) == (30, result.global_step)
    # distinct policies, each loadable like best_agent.pt; the last one is the final agent
    agents = {m: load_agent(snapshot_path(cfg.out, m)) for m in MILESTONES}
    assert agents[5].num_updates < agents[10].num_updates < agents[25].num_updates
    assert agents[25].num_updates < agents[30].num_updates
    actors = {m: a.state_dict()["actor"] for m, a in agents.items()}
    assert not _same_tensors(actors[5], actors[10])
    assert not _same_tensors(actors[10], actors[25])
    assert not _same_tensors(actors[25], actors[30])
    assert_same_state(agents[30], result.agent)


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"algo": "fapl", "reward": "entropy"}, "reward"),
        ({"reward": "learnt"}, "reward"),
        ({"algo": "fapl", "episodes": 100, "exploration_episodes": 100}, "episodes"),
        ({"algo": "apl", "demos": 5}, "demos"),
        ({"algo": "fapl", "labels": 0}, "labels"),
        ({"algo": "fapl", "labels_per_round": 0}, "labels_per_round"),
        ({"algo": "fapl", "round_every": 0}, "round_every"),
        ({"algo": "fapl", "segment_length": 1}, "segment_length"),
        ({"algo": "fapl", "selection": "best"}, "selection"),
        ({"algo": "fapl", "rater": "people"}, "rater"),
        ({"algo": "fapl", "wait_for_rounds": True}, "wait_for_rounds"),  # synthetic: at once
        ({"algo": "fapl", "wait_for_rounds": 1}, "wait_for_rounds"),
        ({"algo": "fapl", "rater_weights": "votes"}, "rater_weights"),
        ({"algo": "fapl", "rater_weights": "gold"}, "rater_weights"),  # synthetic: no gold
        ({"algo": "fapl", "rater_beta": 0.0}, "rater_beta"),
        ({"algo": "fapl", "rater_gamma": 1.5}, "rater_gamma"),
        ({"algo": "fapl", "rater_mistake": -0.1}, "rater_mistake"),
        ({"algo": "fapl", "rater_tie": math.nan}, "rater_tie"),
        ({"algo": "apl", "heldout_segments": -1}, "heldout_segments"),
        ({"algo": "apl", "reward_epochs": 0}, "reward_epochs"),
        ({"algo": "fapl", "reward_inputs": "pixels"}, "reward_inputs"),
        ({"algo": "fapl", "reward_output": "relu"}, "reward_output"),
        ({"algo": "fapl", "snapshot_labels": (0, 10)}, "snapshot_labels"),
        ({"algo": "fapl", "snapshot_labels": (500, 250)}, "snapshot_labels"),
        ({"algo": "fapl", "labels": 100, "snapshot_labels": (50, 150)}, "snapshot_labels"),
        ({"algo": "fapl", "snapshot_labels": ()}, "snapshot_labels"),
        ({"snapshot_labels": (10,)}, "snapshot_labels"),
    ],
)
def test_preference_config_is_validated(changes, field):
    with pytest.raises(ValueError, match=rf"^TrainConfig\.{field}\b"):
        TrainConfig(**changes)


def test_preference_config_defaults_and_round_trip():
    fapl = TrainConfig(algo="fapl")
    assert fapl.reward == "learnt" and fapl.episodes == 3_000 + 10_000
    assert (fapl.labels, fapl.segment_length, fapl.selection) == (1500, 35, "disagreement")
    assert TrainConfig(algo="apl").episodes == 10_000
    assert TrainConfig().reward == "handcrafted"
    assert TrainConfig.from_dict(fapl.to_dict()) == fapl  # rater_beta = inf survives JSON
    import json

    assert TrainConfig.from_dict(json.loads(json.dumps(fapl.to_dict()))) == fapl


def test_fapl_train_help_shows_every_preference_option_with_its_default(capsys):
    import dataclasses
    import re

    from fapl.cli import main
    from trainer.flags import PREFERENCE, flag_of, option

    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    section = text.split(PREFERENCE + ":")[1]
    preference = [
        f
        for f in dataclasses.fields(TrainConfig)
        if flag_of(f) is not None and flag_of(f).group == PREFERENCE
    ]
    assert {"labels", "selection", "rater", "rater_beta", "segment_length"} <= {
        f.name for f in preference
    }
    defaults = TrainConfig()
    for f in preference:
        value = getattr(defaults, f.name)
        if value is None:  # --service-url etc.: nothing to show
            continue
        if isinstance(value, bool):  # --wait-for-rounds: a switch, its wording shown
            assert re.search(rf"{option(f)} [^(]*\({flag_of(f).default}\)", section), option(f)
            continue
        found = re.search(rf"{option(f)} [A-Z_]+ [^(]*\(([^)]*)\)", section)
        assert found, option(f)
        shown = found.group(1)
        assert (shown == value) if isinstance(value, str) else float(shown) == value, option(f)


def test_the_cli_builds_a_fapl_config():
    import argparse

    from trainer.cli import build_config, register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(
        ["train", "--algo", "fapl", "--labels", "300", "--rater", "synthetic", "--rater-beta", "2"]
    )
    cfg, resume = build_config(args)
    assert (cfg.algo, cfg.reward, cfg.labels, cfg.rater_beta, resume) == (
        "fapl",
        "learnt",
        300,
        2.0,
        False,
    )
    service = ["--rater", "service", "--service-url", "http://127.0.0.1:8000"]
    service += ["--service-run", "3", "--service-store", "store", "--wait-for-rounds"]
    cfg, _ = build_config(parser.parse_args(["train", "--algo", "fapl", *service]))
    assert cfg.wait_for_rounds is True and cfg.rater == "service"
