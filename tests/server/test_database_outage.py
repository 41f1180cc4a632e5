"""PostgreSQL stopped for a while during labelling, then started again.

A real ``fapl serve`` on a PostgreSQL server of the test's own (never the shared cluster),
``fapl rate --synthetic`` raters labelling through it, and a ``fapl worker`` waiting for
jobs. ``pg_ctl stop -m fast`` takes the database away mid-labelling: the service keeps
running and answers 503 ``database_unavailable`` ("the database is unavailable; retry")
instead of 500; the raters and the worker wait. Started again, the service recovers by
itself (its pool checks connections before use) and the raters finish: every judgement a
rater was told is stored is stored exactly once, every pair has its K judgements, no lease
is left behind. A training job the worker was running when the database went away trains
on through it: its heartbeats fail and are sent again, and once the database is back they
reach the service again (the cancel sent then stops it at its next beat). The worker, which
never gave up, then runs the job queued afterwards.
"""

from __future__ import annotations

import re
import subprocess
import sys
import time
from collections import Counter

import httpx
from conftest import REPO, Lines, store_pairs
from loop_checks import TINY_FAPL
from sqlalchemy import select
from test_worker import TINY

from server.client import ApiClient
from server.db import Database
from server.db.models import Assignment, Query

# Enough pairs, and enough thinking per pair, that the raters are still labelling when the
# outage starts, also against a fast server on a busy machine (with 16 pairs and 50 ms they
# could finish before `pg_ctl stop` had taken the database away).
PAIRS, K, RATERS = 30, 2, 2
V = "/api/v1"
OUTAGE_S = 2.0
# A SAC job that trains for as long as the test needs (it is cancelled): the worker
# tests' tiny config, as their cancel test runs it.
LONG_JOB = {**TINY, "episodes": 100_000, "eval_every": 0}


def _wait(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def test_postgresql_stopped_during_labelling_loses_nothing(private_postgres, tmp_path, served):
    pg = private_postgres
    with served(pg.url, tmp_path, "--gold-rate", "0") as s:
        token_file = tmp_path / "admin-token"
        token_file.write_text(s.admin_token)
        api = ApiClient(s.base_url, s.admin_token)
        store_pairs(api, tmp_path / "store", pairs=PAIRS, k=K, seed=11)
        probe = {"Authorization": f"Bearer {api.create_rater('probe').token}"}
        worker = subprocess.Popen(
            [sys.executable, "-m", "fapl", "worker", "--url", s.base_url, "--token-file",
             str(token_file), "--runs-dir", str(tmp_path / "runs"), "--poll", "0.3",
             "--heartbeat", "0.5"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
        )  # fmt: skip
        raters = subprocess.Popen(
            [sys.executable, "-m", "fapl", "rate", "--url", s.base_url, "--token-file",
             str(token_file), "--synthetic", str(RATERS), "--seed", "7", "--think-ms", "150",
             "--poll", "0.2", "--idle-exit", "1.5"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
        )  # fmt: skip
        worker_lines = Lines(worker)
        try:
            worker_lines.wait_for("polling", 60)  # it asks for jobs through the outage
            # A training job that runs through the outage (cancelled afterwards).
            training = api.create_job("sac", LONG_JOB)
            _wait(lambda: api.get_job(training.id).status == "running", 60, "the job to run")
            worker_lines.wait_for(f"[job {training.id}]", 60)  # its child trains
            # Mid-labelling: some judgements stored, most still to come.
            _wait(lambda: len(api.judgements()[0]) >= 6, 60, "the raters to start labelling")
            db = Database(pg.url)
            try:
                with db.read() as session:
                    held = set(
                        session.execute(
                            select(Assignment.query_id, Assignment.rater_id).where(
                                Assignment.state == "leased"
                            )
                        ).all()
                    )
            finally:
                db.dispose()
            pg.stop()

            with httpx.Client(base_url=s.base_url, timeout=10) as c:
                r = c.post(f"{V}/pairs/next", headers=probe)
                assert r.status_code == 503, r.text
                assert r.json() == {
                    "detail": "the database is unavailable; retry",
                    "code": "database_unavailable",
                }
                assert r.headers["retry-after"] == "1"
                ready = c.get("/readyz")
                assert ready.status_code == 503 and ready.json()["code"] == "database_unavailable"
                assert c.get("/healthz").json() == {"status": "ok"}  # the process lives on
                time.sleep(OUTAGE_S)  # the raters and the worker keep asking meanwhile
                assert c.post(f"{V}/pairs/next", headers=probe).status_code == 503
            assert raters.poll() is None and worker.poll() is None  # nobody gave up
            worker_lines.wait_for(f"job {training.id}: heartbeat failed", 30)

            pg.start()
            _wait(lambda: _ready(s.base_url), 30, "the service to be ready again")
            out, _ = raters.communicate(timeout=90)
            assert raters.returncode == 0, out
            assert "retrying" in out and "answers again" in out, out  # they met the outage

            # Every acknowledged judgement stored exactly once; every pair has its K.
            acknowledged = int(re.search(r"stored (\d+) judgements", out).group(1))
            rows, _ = api.judgements(limit=1000)
            assert acknowledged == len(rows) == PAIRS * K, out
            assert len({(r["query_id"], r["rater_id"]) for r in rows}) == len(rows)
            per_pair = Counter(r["query_id"] for r in rows)
            assert len(per_pair) == PAIRS and set(per_pair.values()) == {K}
            judged = {(r["query_id"], r["rater_id"]) for r in rows}
            assert held <= judged  # a pair held through the outage was judged by its holder
            db = Database(pg.url)
            try:
                with db.read() as session:
                    leased = session.scalars(
                        select(Assignment.query_id).where(Assignment.state == "leased")
                    ).all()
                    statuses = Counter(session.scalars(select(Query.status)))
            finally:
                db.dispose()
            assert leased == [] and statuses == {"closed": PAIRS}

            # The job trained on and its beats reach the service again: a cancel now is
            # heard at the next beat, and the child checkpoints and stops.
            assert api.get_job(training.id).status == "running"
            api.cancel_job(training.id)
            worker_lines.wait_for(f"job {training.id}: cancelled", 60)

            # The worker waited through the outage and claims what is queued now.
            # (A kind it does not run: refused at once, no training needed.)
            job = api.create_job("replay", {})
            _wait(lambda: api.get_job(job.id).status == "failed", 30, "the worker's claim")
            assert "cannot run jobs of kind 'replay'" in api.get_job(job.id).message
            worker.terminate()
            assert worker.wait(timeout=30) == 0, worker_lines.text()
            assert "503 database_unavailable" in worker_lines.text()  # it met the outage
        finally:
            api.close()
            for proc in (raters, worker):
                if proc.poll() is None:
                    proc.terminate()
                    proc.communicate(timeout=30)


def _ready(base_url: str) -> bool:
    try:
        return httpx.get(f"{base_url}/readyz", timeout=5).status_code == 200
    except httpx.HTTPError:
        return False


def test_only_connection_errors_count_as_the_database_being_unavailable(tmp_path):
    """Real errors: a refused PostgreSQL connection and a SQLite database locked by another
    process mean "retry" (503); a bad statement stays a bug (500)."""
    import socket
    import sqlite3

    from sqlalchemy import create_engine, text
    from sqlalchemy.exc import DBAPIError

    from server.db.availability import database_unavailable

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    engine = create_engine(f"postgresql+psycopg://postgres@127.0.0.1:{port}/x")
    try:
        with engine.connect():
            raise AssertionError("connected to a closed port")
    except DBAPIError as exc:
        assert database_unavailable(exc)
    finally:
        engine.dispose()

    path = tmp_path / "locked.sqlite3"
    holder = sqlite3.connect(path)
    holder.execute("CREATE TABLE t (x)")
    holder.commit()
    holder.execute("BEGIN IMMEDIATE")
    engine = create_engine(f"sqlite:///{path}", connect_args={"timeout": 0})
    try:
        with engine.connect() as conn:
            try:
                conn.execute(text("INSERT INTO t VALUES (1)"))
                raise AssertionError("wrote to a locked database")
            except DBAPIError as exc:
                assert database_unavailable(exc)
            try:
                conn.execute(text("SELECT * FROM no_such_table"))
                raise AssertionError("read a missing table")
            except DBAPIError as exc:
                assert not database_unavailable(exc)
    finally:
        engine.dispose()
        holder.rollback()
        holder.close()
    assert not database_unavailable(ValueError("not a database error"))


def test_a_fapl_job_waits_through_an_outage_mid_round(private_postgres, tmp_path, served):
    """The trainer's side: a FAPL job labelled by the service's raters has a round out when
    the database goes away. Asking and polling get 503 (or no answer); the child trains on
    and polls again, and once the database is back the round completes and the run ends
    ``done``, each judgement it used the service's, once. (Were a 5xx not taken
    as "ask again later", the child would fail and so would the job.)"""
    from trainer.checkpoint import load_checkpoint

    pg = private_postgres
    with served(pg.url, tmp_path, "--gold-rate", "0") as s:
        token_file = tmp_path / "admin-token"
        token_file.write_text(s.admin_token)
        headers = {"Authorization": f"Bearer {s.admin_token}"}
        with httpx.Client(base_url=s.base_url, headers=headers, timeout=30) as c:
            # long enough that training outlasts the outage and the round after it
            config = {**TINY_FAPL, "episodes": 40}
            job = c.post(f"{V}/jobs", json={"kind": "fapl", "config": config}).json()
        raters = subprocess.Popen(
            [sys.executable, "-m", "fapl", "rate", "--url", s.base_url, "--token-file",
             str(token_file), "--synthetic", "2", "--poll", "0.2", "--think-ms", "800"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
        )  # fmt: skip
        runs = tmp_path / "runs"
        worker = subprocess.Popen(
            [sys.executable, "-m", "fapl", "worker", "--url", s.base_url, "--token-file",
             str(token_file), "--runs-dir", str(runs), "--store", str(tmp_path / "store"),
             "--poll", "0.3", "--heartbeat", "0.5"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
        )  # fmt: skip
        worker_lines = Lines(worker)
        try:
            with httpx.Client(base_url=s.base_url, headers=headers, timeout=30) as c:

                def round_out() -> bool:
                    r = c.get(f"{V}/runs/{job['id']}/status")
                    return r.status_code == 200 and r.json()["queries"].get("open", 0) > 0

                _wait(round_out, 180, "a round to be asked")
                pg.stop()
                time.sleep(OUTAGE_S + 1.0)  # the child polls every 0.2 s meanwhile
                assert worker.poll() is None and raters.poll() is None
                pg.start()
                _wait(lambda: _ready(s.base_url), 30, "the service to be ready again")

                def finished() -> bool:
                    r = c.get(f"{V}/jobs/{job['id']}")
                    return r.status_code == 200 and r.json()["status"] in ("done", "failed")

                _wait(finished, 300, "the job to finish")
                final = c.get(f"{V}/jobs/{job['id']}").json()
                stored = c.get(
                    f"{V}/judgements", params={"run_id": job["id"], "limit": 1000}
                ).json()["judgements"]
            assert final["status"] == "done", (final, worker_lines.text()[-3000:])
            log = (runs / f"job-{job['id']}" / "train.log").read_text()
            assert "Traceback" not in log, log[-3000:]
            state = load_checkpoint(runs / f"job-{job['id']}").state["reward"]
            # the round that was out through the outage was completed and fitted
            assert state["rounds"] >= 1 and state["labels_used"] >= TINY_FAPL["labels_per_round"]
            assert state["labelled"] and state["pending"] == {}
            ids = [j["id"] for j in state["judgements"]]
            assert ids == sorted(set(ids)) and set(ids) <= {j["id"] for j in stored}
            assert "503 database_unavailable" in worker_lines.text()  # its beats met it too
        finally:
            for proc in (worker, raters):
                if proc.poll() is None:
                    proc.terminate()
                    proc.communicate(timeout=60)
