"""The whole loop through the service (rater "service"): a FAPL job run by a real ``fapl
worker`` publishes its pairs to the segment store and registers them as the job's queries;
two synthetic raters (``fapl rate``, separate processes with their own tokens, a second
per pair) judge them through the HTTP API; the trainer polls the judgements back, averages the two per pair,
refits and relabels, and trains on while it waits. The worker is killed with -9 once its
first round is out; a second worker takes the job over when the lease has run out and
resumes it from the checkpoint the orphaned child wrote. Checked on both databases: every
judgement the trainer used is the service's, once, in id order (none skipped or used twice
across the takeover); each label is what the raters' deterministic answer on the published
(replayable) segments is; the run finishes ``done``; nothing is left open for raters when
it ends."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import REPO
from test_worker import V, wait_for, worker

from fapl.process import default_sigint
from server.store import SegmentStore
from trainer.checkpoint import load_checkpoint
from trainer.config import TrainConfig
from trainer.preference.score import step_scores

TINY_FAPL = {
    "humans": 2,
    "episodes": 9,
    "num_envs": 2,
    "demos": 2,
    "exploration_episodes": 3,
    "temporary_episodes": 1,
    "learning_starts": 64,
    "buffer_capacity": 5_000,
    "batch_size": 32,
    "updates_per_step": 0.25,
    "eval_every": 0,
    "tensorboard": False,
    "progress_every": 0,
    "sac": {"hidden_sizes": [32, 32]},
    "labels": 8,
    "labels_per_round": 4,
    "round_every": 60,
    "segment_length": 10,
    "reward_hidden": 16,
    "reward_epochs": 5,
    "heldout_segments": 0,
    "rater": "service",
    "raters_per_pair": 2,
    "poll_every": 0.2,
}


def _run_judgements(c, run_id):
    out, cursor = [], 0
    while True:
        page = c.get(f"{V}/judgements", params={"after": cursor, "run_id": run_id}).json()
        out += page["judgements"]
        if not page["judgements"]:
            return out
        cursor = page["next_cursor"]


@pytest.mark.parametrize(
    "db_url", [pytest.param("postgresql", marks=pytest.mark.postgres)], indirect=True
)  # SQLite: test_make_run's --synthetic run labels a demo FAPL job through the service
def test_a_fapl_job_learns_from_the_services_raters(service, tmp_path):
    s, c, token_file = service
    store_dir = tmp_path / "store"  # fapl_serve's --store
    job = c.post(f"{V}/jobs", json={"kind": "fapl", "config": TINY_FAPL}).json()
    raters = subprocess.Popen(
        [sys.executable, "-m", "fapl", "rate", "--url", s.base_url, "--token-file",
         str(token_file), "--synthetic", "2", "--poll", "0.2", "--think-ms", "1000"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
        preexec_fn=default_sigint,  # Ctrl-C as from a terminal, also in a background job
    )  # fmt: skip
    runs = tmp_path / "runs"
    # The workers are given the same store as a URL: the trainer publishes through the
    # object-store code path (upload, read back, exclusive publish) and the service reads
    # the files it published from its directory.
    url = f"file://{store_dir}"
    store = ("--store", url, "--lease", "5", "--heartbeat", "1")
    first = worker(s.base_url, token_file, runs, *store, "--name", "a")
    second = None
    try:
        deadline = time.monotonic() + 180
        while not c.get(f"{V}/runs/{job['id']}/status").json()["queries"]["open"]:
            assert time.monotonic() < deadline and first.poll() is None, "no round was asked"
            time.sleep(0.2)
        first.send_signal(signal.SIGKILL)  # mid-round: its pairs are out, being judged
        first.wait(timeout=10)
        second = worker(s.base_url, token_file, runs, *store, "--name", "b")
        done = wait_for(c, job["id"], {"done", "failed"}, timeout=300)
    finally:
        for p in (first, second):
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGTERM)
        out = second.communicate(timeout=60)[0] if second is not None else ""
        raters.send_signal(signal.SIGINT)
        rated, _ = raters.communicate(timeout=60)
    log = (runs / f"job-{job['id']}" / "train.log").read_text()
    assert done["status"] == "done", f"{done}\n{out}\n{log}\n{rated}"
    assert "resuming from its checkpoint" in out, out
    assert done["worker"] == "b" and done["attempt"] == 2, done
    assert "pairs labelled" in log.split("resumed", 1)[1], log  # the round it was killed in
    assert "asked 4 pairs" in log, log

    run_dir = runs / f"job-{job['id']}"
    ckpt = load_checkpoint(run_dir)
    cfg = TrainConfig.from_saved(ckpt.config)
    assert cfg.service_run == job["id"] and cfg.rater == "service"
    state = ckpt.state["reward"]
    used = state["judgements"]
    stored = _run_judgements(c, job["id"])
    assert stored, (out, rated)
    assert state["rounds"] >= 1 and state["labels_used"] >= 4
    labelled = state["labelled"]
    assert labelled and state["pending"] == {}
    # every judgement the trainer read is the service's, once, in id order
    ids = [j["id"] for j in used]
    assert ids == sorted(set(ids)) and set(ids) <= {j["id"] for j in stored}
    cursor = state["source"]["cursor"]
    assert set(ids) == {j["id"] for j in stored if j["id"] <= cursor}  # none skipped
    # after its last poll only its final round's pairs can still have been judged
    final_round = {int(q) for q, key in state["source"]["keys"].items() if key not in labelled}
    assert {j["query_id"] for j in stored if j["id"] > cursor} <= final_round

    # each label is the mean of the two raters' answers on the published segments, which
    # replay from the store exactly (two deterministic raters: the same answer each)
    keys = {v: k for k, v in state["source"]["keys"].items()}
    by_query = {}
    for j in stored:
        by_query.setdefault(j["query_id"], []).append(j)
    segments = SegmentStore(store_dir)
    for key, index in labelled.items():
        votes = by_query[int(keys[key])]
        assert len(votes) == 2 and len({v["rater_id"] for v in votes}) == 2
        q = c.get(f"{V}/queries/{keys[key]}").json()
        a, b = (
            step_scores([r.rater_view(cfg_fov(cfg)) for r in segments.read(x).records]).sum()
            for x in (q["segment_a"], q["segment_b"])
        )
        truth = 1.0 if a > b else 0.0 if a < b else 0.5
        assert state["prefs"][index] == truth == np.mean([v["preference"] for v in votes])
        assert q["segment_a"].startswith(f"run{job['id']}.")

    # when the run ended nothing was left open for the raters
    status = c.get(f"{V}/runs/{job['id']}/status").json()
    assert status["queries"].get("open", 0) == 0, status


def cfg_fov(cfg):
    from envsim.scenarios import make_config

    return make_config(cfg.preset).fov


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)  # not a database matter
def test_a_service_job_needs_a_worker_with_a_store(service, tmp_path):
    s, c, token_file = service
    job = c.post(f"{V}/jobs", json={"kind": "fapl", "config": TINY_FAPL}).json()
    proc = worker(s.base_url, token_file, tmp_path / "runs", "--once")
    out, _ = proc.communicate(timeout=120)
    failed = c.get(f"{V}/jobs/{job['id']}").json()
    assert failed["status"] == "failed" and "--store" in failed["message"], (failed, out)
