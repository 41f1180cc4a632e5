"""The deployment's topology without Docker (docker-compose.yml's services, scaled to two):
two ``fapl serve`` processes and two ``fapl worker`` processes on one PostgreSQL, sharing
one segment store and one runs directory, with synthetic raters labelling through both
services at once.

One queued FAPL job labelled by the service's raters (``rater`` "service") is claimed by
exactly one worker; killed with ``kill -9`` while its second preference round is out (the
first closed), its job is taken over by the other worker (which reaches the other service)
once the lease runs out (never while the first still held it), resumed from its checkpoint
and finished: the audit log shows one claim, one takeover and one ``done``, and no attempt
ever overlapped another. Meanwhile the raters on both services judge every pair K times
-- the operator's and the job's -- each judgement stored once; the trainer used every
judgement of its run once, in id order, none skipped, across the two workers and the two
services; each label is the raters' deterministic answer; nothing is left open. (That the resumed run is bit-exact is
test_worker's; this test is about who runs what, where.)
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from collections import Counter
from datetime import datetime

import httpx
import pytest
from conftest import REPO, Lines, store_pairs
from loop_checks import TINY_FAPL, check_labels_are_the_answers, finished_state
from sqlalchemy import select

from server.client import ApiClient
from server.db import Database
from server.db.models import Assignment

pytestmark = pytest.mark.postgres

PAIRS, K, LABELS = 20, 2, 4
# A tiny FAPL run through the service (test_service_loop's, without demonstrations, two
# rounds of 2 pairs from the end of one episode of exploration): the test is about who runs
# it, not how well.
JOB = {
    **TINY_FAPL,
    "episodes": 6,
    "demos": 0,
    "exploration_episodes": 1,
    "temporary_episodes": 0,
    "round_every": 10,  # the second round soon after the first closes
    "end_wait": 60,
    "progress_every": 0.5,
    "labels": LABELS,
    "labels_per_round": 2,
}


def start(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "fapl", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=REPO,
    )


def test_two_services_and_two_workers_on_one_postgresql(postgres_schema, tmp_path, served):
    runs = tmp_path / "runs"
    with (
        postgres_schema() as url,
        served(url, tmp_path, "--gold-rate", "0", admin_name="root-a", log_name="a.log") as a,
        served(url, tmp_path, "--gold-rate", "0", admin_name="root-b", log_name="b.log") as b,
    ):
        # The trainer's side: segments into the shared store, registered through one service.
        api_a, api_b = ApiClient(a.base_url, a.admin_token), ApiClient(b.base_url, b.admin_token)
        procs: list[subprocess.Popen] = []
        try:
            # (below the job's pairs, which the raters see first: the trainer waits for them)
            store_pairs(
                api_a, tmp_path / "store", pairs=PAIRS, k=K, seed=5, prefix="d", priority=-1
            )
            job = api_b.create_job("fapl", JOB)  # an operator launches through the other one

            tokens = {}
            for name, srv in (("a", a), ("b", b)):
                tokens[name] = tmp_path / f"token-{name}"
                tokens[name].write_text(srv.admin_token)
            workers, worker_procs = {}, {}
            for name, srv, token in (("w1", a, tokens["a"]), ("w2", b, tokens["b"])):
                proc = start(
                    "worker", "--url", srv.base_url, "--token-file", str(token),
                    "--runs-dir", str(runs), "--name", name, "--lease", "5", "--heartbeat", "1",
                    "--poll", "0.3", "--store", str(tmp_path / "store"),
                )  # fmt: skip
                procs.append(proc)
                worker_procs[name] = proc
                workers[name] = Lines(proc)
            # Exactly one worker claims the job; the other keeps polling, claiming nothing.
            deadline = time.monotonic() + 60
            while (running := api_a.get_job(job.id)).status != "running":
                assert time.monotonic() < deadline, running
                time.sleep(0.2)
            first = running.worker
            other = "w2" if first == "w1" else "w1"
            assert running.attempt == 1
            workers[first].wait_for("holds", 90)  # its child has the job directory
            assert f"job {job.id}" not in workers[other].text()
            assert api_b.get_job(job.id).worker == first  # both services see the same owner

            # Raters on both services label while the job changes hands: with K = 2 each
            # judges every pair, the job's first (the trainer waits for them) and the
            # operator's, and stops after the last.
            raters = []
            for name, srv in (("a", a), ("b", b)):
                proc = start(
                    "rate", "--url", srv.base_url, "--token-file", str(tokens[name]),
                    "--synthetic", "1", "--seed", str(ord(name)), "--think-ms", "300",
                    "--poll", "0.2", "--labels", str(PAIRS + LABELS),
                )  # fmt: skip
                procs.append(proc)
                raters.append(proc)

            # kill -9 the worker that runs it once its second round is out (the first one
            # closed: its judgements were polled through this worker's service, and the
            # second's pairs are being judged through both): its child stops with a
            # checkpoint; nobody takes the job over while its lease lasts, then the other
            # worker does, and its child resumes the round from the checkpoint's cursor,
            # polling the other service, once the first child is gone.
            deadline = time.monotonic() + 120
            while sum((queries := api_a.run_status(job.id).queries).values()) < LABELS:
                assert time.monotonic() < deadline, workers[first].text()
                time.sleep(0.1)
            assert queries["open"], f"the round closed already: {queries}"
            killed = worker_procs[first]
            killed.send_signal(signal.SIGKILL)
            killed.wait(timeout=10)
            lease_end = api_b.get_job(job.id).lease_expires_at  # no heartbeat renews it now
            workers[other].wait_for(f"job {job.id} (fapl, attempt 2)", 60)
            deadline = time.monotonic() + 180
            while (done := api_b.get_job(job.id)).status != "done":
                assert done.status == "running" and time.monotonic() < deadline, done
                time.sleep(0.3)
            assert done.worker == other and done.attempt == 2, done

            # The raters on both services finish: every pair judged K times, once each.
            acknowledged = 0
            for proc in raters:
                out, _ = proc.communicate(timeout=90)
                assert proc.returncode == 0, out
                acknowledged += int(re.search(r"stored (\d+) judgements", out).group(1))
            rows, _ = api_b.judgements(limit=1000)
            assert acknowledged == len(rows) == (PAIRS + LABELS) * K
            assert len({(r["query_id"], r["rater_id"]) for r in rows}) == len(rows)
            assert set(Counter(r["query_id"] for r in rows).values()) == {K}

            # The trainer used each of its run's judgements once, in id order, none skipped,
            # across both workers and both services; each label is the raters' answer;
            # nothing is left open (read through the service the first worker used).
            headers = {"Authorization": f"Bearer {a.admin_token}"}
            with httpx.Client(base_url=a.base_url, headers=headers, timeout=30) as c:
                state = finished_state(c, job.id, runs / f"job-{job.id}")
                assert state["labels_used"] == len(state["labelled"]) == LABELS
                check_labels_are_the_answers(c, state, tmp_path / "store")

            # The job's history: created, claimed by one, taken over by the other after the
            # lease ran out (not before), done by the second attempt. One runner at a time.
            entries = []
            cursor = 0
            while page := api_a._json("GET", "/audit", params={"after": cursor, "limit": 500})[
                "entries"
            ]:
                entries += page
                cursor = page[-1]["id"]
            history = [e for e in entries if e["target"] == f"run:{job.id}"]
            actions = [e["action"] for e in history]
            assert actions == ["job.create", "job.claim", "job.takeover", "run.status"], history
            claim, takeover = history[1], history[2]
            assert claim["details"] == {"worker": first, "attempt": 1}
            assert takeover["details"] == {"worker": other, "attempt": 2, "took_over_from": first}
            assert datetime.fromisoformat(takeover["at"].replace("Z", "+00:00")) >= lease_end
            assert history[3]["details"] == {"status": "done"}
            # One training process at a time in the job's directory: each one released it
            # before the next took it.
            log = (runs / f"job-{job.id}" / "train.log").read_text()
            turns = re.findall(r"training process (\d+) (holds|releases) ", log)
            assert [what for _, what in turns] == ["holds", "releases"] * 2, log
            assert turns[0][0] == turns[1][0] != turns[2][0] == turns[3][0], turns
            before, after = log.split("resumed", 1)
            assert "round 1: 2/4 labels" in before and "round 2: 4/4 labels" in after, log
        finally:
            for client in (api_a, api_b):
                client.close()
            for proc in procs:
                if proc.poll() is None:
                    proc.terminate()
                    try:
                        proc.communicate(timeout=30)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.communicate()
        db = Database(url)
        try:
            with db.read() as session:
                leased = session.scalars(
                    select(Assignment.query_id).where(Assignment.state == "leased")
                ).all()
            assert leased == []  # no lease left behind
        finally:
            db.dispose()
