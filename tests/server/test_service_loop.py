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
it ends. Then the same with ``rater_weights="gold"`` and one rater always wrong: the labels
follow the rater the gold pairs show reliable."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import httpx
import numpy as np
import pytest
from conftest import REPO
from loop_checks import TINY_FAPL, answer, check_labels_are_the_answers, finished_state, fov_of
from test_worker import V, wait_for, worker

from fapl.process import default_sigint


@pytest.mark.slow  # the default suite has it as test_deployment (two services, PostgreSQL)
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

    # every judgement the trainer read is the service's, once, in id order, none skipped;
    # each label is the mean of the two raters' answers on the published segments, which
    # replay from the store exactly (two deterministic raters: the same answer each); when
    # the run ended nothing was left open for the raters
    state = finished_state(c, job["id"], runs / f"job-{job['id']}")
    assert state["labels_used"] >= 4
    check_labels_are_the_answers(c, state, store_dir)


def _rater(s, token_file, seed, *knobs):
    return subprocess.Popen(
        [sys.executable, "-m", "fapl", "rate", "--url", s.base_url, "--token-file",
         str(token_file), "--synthetic", "1", "--seed", str(seed), "--poll", "0.2", *knobs],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
        preexec_fn=default_sigint,
    )  # fmt: skip


GOLD = 6  # gold pairs each rater judges before the job's


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)  # the SQL: test_agreement's
def test_gold_weights_make_the_labels_follow_the_reliable_rater(db_url, tmp_path, served):
    """An operator's gold pairs and a FAPL job with ``rater_weights="gold"``, judged by a
    reliable and an always-wrong ``fapl rate`` rater (gold rate 1: each judges every gold
    pair before the job's): the trainer weighs the wrong rater less (its gold agreement,
    read from the service) and every label it stores is on the reliable rater's side,
    where the plain mean would be 0.5."""
    from server.client import ApiClient
    from server.store import SegmentStore
    from server.store.synthetic import random_segment
    from trainer.preference.aggregate import reliability
    from trainer.preference.score import step_scores

    store_dir, runs = tmp_path / "store", tmp_path / "runs"
    with (
        served(db_url, tmp_path, "--gold-rate", "1") as s,
        httpx.Client(
            base_url=s.base_url, headers={"Authorization": f"Bearer {s.admin_token}"}, timeout=30
        ) as c,
    ):
        token_file = tmp_path / "token"
        token_file.write_text(s.admin_token)
        api = ApiClient(s.base_url, s.admin_token)
        rng = np.random.default_rng(3)
        gold = []
        while len(gold) < GOLD:
            a, b = (random_segment(rng, length=10, n_humans=2, episode=len(gold)) for _ in "ab")
            ra, rb = (step_scores([r.rater_view() for r in x.records]).sum() for x in (a, b))
            if ra != rb:
                gold.append((a, b, 1.0 if ra > rb else 0.0))
        segments = [x for a, b, _ in gold for x in (a, b)]
        api.register_stored(segments, SegmentStore(store_dir).write_segments(segments).name)
        api.register_queries(
            [
                {"segment_a": a.segment_id, "segment_b": b.segment_id,
                 "required_judgements": 2, "is_gold": True, "gold_preference": g}
                for a, b, g in gold
            ]
        )  # fmt: skip
        config = {
            **TINY_FAPL, "episodes": 2, "demos": 0, "exploration_episodes": 1,
            "temporary_episodes": 0, "labels": 4, "end_wait": 60, "rater_weights": "gold",
        }  # fmt: skip
        job = api.create_job("fapl", config)
        raters = [_rater(s, token_file, 1), _rater(s, token_file, 2, "--mistake", "1")]
        try:
            proc = worker(s.base_url, token_file, runs, "--store", str(store_dir), "--once")
            out, _ = proc.communicate(timeout=300)
            scores, _ = api.gold_agreement()
        finally:
            for r in raters:
                r.send_signal(signal.SIGINT)
            rated = [r.communicate(timeout=60)[0] for r in raters]
            api.close()
        done = c.get(f"{V}/jobs/{job.id}").json()
        log = (runs / f"job-{job.id}" / "train.log").read_text()
        assert done["status"] == "done", f"{done}\n{out}\n{log}\n{rated}"
        ids = {r["name"]: r["id"] for r in c.get(f"{V}/raters").json()}
        good, bad = str(ids["synthetic-1-0"]), str(ids["synthetic-2-0"])
        assert {str(g.rater_id): g.n_gold for g in scores} == {good: GOLD, bad: GOLD}
        state = finished_state(c, job.id, runs / f"job-{job.id}")
        queries = {qid: c.get(f"{V}/queries/{qid}").json() for qid in state["query_of"].values()}
    assert state["weights"] == {good: reliability(GOLD, 0.0), bad: reliability(GOLD, 1.0)}
    assert state["weights"][bad] < 0.5 < state["weights"][good]
    assert "gold-pair weights" in log, log
    fov = fov_of(state["config"])
    votes = {}
    for j in state["stored"]:
        votes.setdefault(j["query_id"], {})[str(j["rater_id"])] = j["preference"]
    assert len(state["labelled"]) == 4
    for key, index in state["labelled"].items():
        qid = state["query_of"][key]
        truth = answer(queries[qid], store_dir, fov)
        vote = votes[qid]
        assert vote[good] == truth and vote[bad] == (1.0 - truth)  # wrong unless a tie
        w = state["weights"]
        label = (w[good] * vote[good] + w[bad] * vote[bad]) / (w[good] + w[bad])
        assert state["prefs"][index] == pytest.approx(label)
        assert (state["prefs"][index] > 0.5) == (truth > 0.5), (key, truth)  # not the mean


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)  # not a database matter
def test_a_service_job_needs_a_worker_with_a_store(service, tmp_path):
    s, c, token_file = service
    job = c.post(f"{V}/jobs", json={"kind": "fapl", "config": TINY_FAPL}).json()
    proc = worker(s.base_url, token_file, tmp_path / "runs", "--once")
    out, _ = proc.communicate(timeout=120)
    failed = c.get(f"{V}/jobs/{job['id']}").json()
    assert failed["status"] == "failed" and "--store" in failed["message"], (failed, out)
