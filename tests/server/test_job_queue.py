"""The job queue on PostgreSQL is procrastinate's (server.job_queue): every job is a
procrastinate job that moves with its run -- created, claimed (through procrastinate's
SKIP LOCKED fetch, never the same job twice), taken over after its lease (retried through
procrastinate, still one live job), cancelled, done or failed -- and ``fapl db upgrade``
installs procrastinate's schema on a fresh database and on one from before the queue."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import UTC, datetime, timedelta
from pathlib import Path

import procrastinate
import pytest
from conftest import fresh_postgres_schema
from sqlalchemy import select, text

from server import jobs
from server.db import Database, current_revision, head_revision, upgrade
from server.db.models import AuditLog, Rater, Run
from server.job_queue import PROCRASTINATE_SCHEMA_MIGRATION, TASK_NAME

V = "/api/v1"
PG = pytest.mark.parametrize(
    "db_url", [pytest.param("postgresql", marks=pytest.mark.postgres)], indirect=True
)
T0 = datetime(2026, 1, 1, 12, tzinfo=UTC)
QUEUES = {1: "sac", 2: "fapl", 4: "sac"}  # the runs of the upgrade test, by id


def queue_jobs(db: Database, run_id: int | None = None) -> list[dict]:
    """procrastinate's jobs (of one run), oldest first."""
    where = "" if run_id is None else "WHERE args->>'run_id' = :run"
    with db.engine.connect() as conn:
        rows = conn.execute(
            text(
                "SELECT id, queue_name, task_name, lock, queueing_lock, args, status::text, "
                f"attempts, priority FROM procrastinate_jobs {where} ORDER BY id"
            ),
            {"run": str(run_id)},
        )
        return [dict(r._mapping) for r in rows]


def events(db: Database, job_id: int) -> list[str]:
    with db.engine.connect() as conn:
        rows = conn.execute(
            text("SELECT type::text FROM procrastinate_events WHERE job_id = :j ORDER BY id"),
            {"j": job_id},
        )
        return [r[0] for r in rows]


def queue_job_id(db: Database, run_id: int) -> int | None:
    with db.read() as session:
        return session.get(Run, run_id).queue_job_id


def live(db: Database, run_id: int) -> list[dict]:
    return [j for j in queue_jobs(db, run_id) if j["status"] in ("todo", "doing")]


def claim(api, op, worker, **kw):
    r = api.client.post(f"{V}/jobs/claim", json={"worker": worker, **kw}, headers=op)
    assert r.status_code == 200, r.text
    return r.json()["job"]


def report(api, op, job, status, worker=None, attempt=None):
    body = {"status": status, "worker": worker, "attempt": attempt}
    return api.client.post(f"{V}/runs/{job}/status", json=body, headers=op)


@PG
def test_a_job_is_a_procrastinate_job_from_creation_to_done(api):
    op = api.add_rater("op", "operator")
    job = api.client.post(f"{V}/jobs", json={"kind": "sac"}, headers=op).json()
    [queued] = queue_jobs(api.database)
    assert queued["queue_name"] == "sac" and queued["task_name"] == TASK_NAME
    assert queued["args"] == {"run_id": job["id"]} and queued["status"] == "todo"
    assert queued["lock"] == queued["queueing_lock"] == f"run:{job['id']}"
    assert queue_job_id(api.database, job["id"]) == queued["id"]

    assert claim(api, op, "w1", kind="fapl") is None  # another queue
    claimed = claim(api, op, "w1", kind="sac")
    assert claimed["id"] == job["id"] and claimed["attempt"] == 1
    assert [j["status"] for j in queue_jobs(api.database)] == ["doing"]

    assert report(api, op, job["id"], "done", "w1", 1).status_code == 200
    [finished] = queue_jobs(api.database)
    assert finished["status"] == "succeeded"
    assert events(api.database, finished["id"]) == ["deferred", "started", "succeeded"]
    assert claim(api, op, "w2") is None


@PG
def test_failed_and_cancelled_jobs_finish_their_procrastinate_jobs(api):
    op = api.add_rater("op", "operator")
    ids = [
        api.client.post(f"{V}/jobs", json={"kind": k}, headers=op).json()["id"]
        for k in ("sac", "apl", "fapl")
    ]
    failing, cancelled_running, cancelled_queued = ids
    assert claim(api, op, "w1", kind="sac")["id"] == failing
    assert claim(api, op, "w2", kind="apl")["id"] == cancelled_running
    assert report(api, op, failing, "failed", "w1", 1).status_code == 200
    assert api.client.post(f"{V}/jobs/{cancelled_running}/cancel", headers=op).status_code == 200
    assert api.client.post(f"{V}/jobs/{cancelled_queued}/cancel", headers=op).status_code == 200
    statuses = {j["args"]["run_id"]: j["status"] for j in queue_jobs(api.database)}
    assert statuses == {
        failing: "failed",
        cancelled_running: "aborted",
        cancelled_queued: "cancelled",
    }
    assert claim(api, op, "w3") is None
    # the cancelled job's worker still learns it at its next heartbeat
    body = {"worker": "w2", "attempt": 1}
    r = api.client.post(f"{V}/jobs/{cancelled_running}/heartbeat", json=body, headers=op)
    assert r.status_code == 200 and r.json()["stop"] is True


@PG
def test_a_takeover_goes_back_through_procrastinate_and_leaves_one_live_job(api):
    op = api.add_rater("op", "operator")
    old = api.client.post(f"{V}/jobs", json={"kind": "sac"}, headers=op).json()
    claim(api, op, "w1", lease_s=30)
    newer = api.client.post(f"{V}/jobs", json={"kind": "sac"}, headers=op).json()
    api.clock.advance(31)  # w1 died

    second = claim(api, op, "w2", lease_s=30)  # the takeover comes before the queued job
    assert second["id"] == old["id"] and second["attempt"] == 2
    [job] = live(api.database, old["id"])
    assert job["status"] == "doing" and job["id"] == queue_job_id(api.database, old["id"])
    assert job["attempts"] == 1 and len(queue_jobs(api.database, old["id"])) == 1
    retried = ["deferred", "started", "deferred_for_retry", "started"]
    assert events(api.database, job["id"]) == retried
    assert [j["status"] for j in live(api.database, newer["id"])] == ["todo"]

    # the old attempt stays fenced out; the new one finishes the one procrastinate job
    assert report(api, op, old["id"], "done", "w1", 1).status_code == 409
    assert live(api.database, old["id"]) == [job]
    assert report(api, op, old["id"], "done", "w2", 2).status_code == 200
    assert [j["status"] for j in queue_jobs(api.database, old["id"])] == ["succeeded"]
    assert claim(api, op, "w3")["id"] == newer["id"]

    # a heartbeat renews the lease in the runs table only: no takeover while it holds
    api.clock.advance(20)
    body = {"worker": "w3", "attempt": 1, "lease_s": 30}
    r = api.client.post(f"{V}/jobs/{newer['id']}/heartbeat", json=body, headers=op)
    assert r.status_code == 200
    api.clock.advance(20)
    assert claim(api, op, "w4") is None
    assert [j["status"] for j in live(api.database, newer["id"])] == ["doing"]


@PG
def test_a_run_reported_running_without_a_claim_leaves_the_queue_and_is_taken_over(api):
    op = api.add_rater("op", "operator")
    job = api.client.post(f"{V}/jobs", json={"kind": "sac"}, headers=op).json()
    assert report(api, op, job["id"], "running").status_code == 200
    assert queue_jobs(api.database) == [] and queue_job_id(api.database, job["id"]) is None
    taken = claim(api, op, "w1")  # it has no lease: the next claim takes it over
    assert taken["id"] == job["id"] and taken["attempt"] == 1
    [redeferred] = live(api.database, job["id"])
    assert redeferred["status"] == "doing"
    assert redeferred["id"] == queue_job_id(api.database, job["id"])


def _setup(db: Database, n: int) -> tuple[int, list[int]]:
    with db.write() as session:
        rater = Rater(name="op", role="operator", token_hash="0" * 64, created_at=T0)
        session.add(rater)
        session.flush()
        ids = [jobs.create_job(session, "sac", {}, actor_id=rater.id, now=T0).id for _ in range(n)]
        return rater.id, ids


@PG
def test_two_workers_claiming_at_once_never_get_the_same_job(database):
    actor, ids = _setup(database, 12)
    other = Database(database.url)  # a second service process's pool
    try:
        # One claim's transaction is open (its job locked) while another claims: the second
        # skips the locked job instead of waiting for it or taking it too.
        held, go = threading.Event(), threading.Event()
        first: list[int] = []

        def hold() -> None:
            with database.write() as session:
                first.append(jobs.claim_job(session, "a", actor_id=actor, now=T0).id)
                held.set()
                go.wait(30)

        t = threading.Thread(target=hold)
        t.start()
        assert held.wait(30)
        with other.write() as session:
            session.execute(text("SET LOCAL lock_timeout = '2s'"))
            second = jobs.claim_job(session, "b", actor_id=actor, now=T0).id
        go.set()
        t.join()
        assert first == [ids[0]] and second == ids[1]

        # Many at once, from both pools: every job claimed exactly once.
        got: list[int] = []
        barrier = threading.Barrier(6)

        def drain(db: Database, name: str) -> None:
            barrier.wait()
            while True:
                with db.write() as session:
                    run = jobs.claim_job(session, name, actor_id=actor, now=T0)
                    if run is None:
                        return
                    got.append(run.id)

        threads = [
            threading.Thread(target=drain, args=(database if i % 2 else other, f"w{i}"))
            for i in range(6)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert sorted(got) == ids[2:]
        assert [j["status"] for j in queue_jobs(database)] == ["doing"] * len(ids)
        with database.read() as session:
            claims = session.scalars(select(AuditLog).where(AuditLog.action == "job.claim"))
            assert sorted(int(a.target.split(":")[1]) for a in claims) == ids
    finally:
        other.dispose()


@PG
def test_a_claim_that_rolls_back_leaves_the_procrastinate_job_queued(database):
    actor, [run_id] = _setup(database, 1)
    with pytest.raises(RuntimeError, match="answer failed"), database.write() as session:
        assert jobs.claim_job(session, "w", actor_id=actor, now=T0).id == run_id
        raise RuntimeError("answer failed")
    assert [j["status"] for j in queue_jobs(database)] == ["todo"]
    with database.write() as session:
        assert jobs.claim_job(session, "w", actor_id=actor, now=T0).id == run_id


@contextmanager
def empty_postgres() -> Iterator[tuple[str, Database]]:
    """A fresh PostgreSQL schema's URL and a :class:`Database` on it (no fapl schema yet)."""
    with fresh_postgres_schema() as url:
        db = Database(url)
        try:
            yield url, db
        finally:
            db.dispose()


@pytest.mark.postgres
def test_fapl_db_upgrade_installs_procrastinate_on_a_fresh_database(fapl_cli):
    with empty_postgres() as (url, db):
        out = fapl_cli("db", "upgrade", "--db", url)
        assert out.returncode == 0, out.stderr
        assert current_revision(db) == head_revision()
        assert queue_jobs(db) == []
        with db.engine.connect() as conn:
            found = conn.execute(text("SELECT to_regproc('procrastinate_fetch_job_v2')")).scalar()
        assert found is not None


@pytest.mark.postgres
def test_upgrading_a_database_with_jobs_puts_them_in_procrastinates_queue(fapl_cli):
    with empty_postgres() as (url, db):
        upgrade(db, "0003")
        with db.write() as session:
            session.execute(
                text(
                    "INSERT INTO runs (id, kind, config, status, created_at, attempt, worker,"
                    " lease_expires_at) VALUES"
                    " (1, 'sac', '{}', 'queued', :t, 0, NULL, NULL),"
                    " (2, 'fapl', '{}', 'running', :t, 1, 'w0', :lease),"
                    " (3, 'sac', '{}', 'done', :t, 1, 'w0', NULL),"
                    " (4, 'sac', '{}', 'queued', :t, 0, NULL, NULL)"
                ),
                {"t": T0, "lease": T0 + timedelta(seconds=60)},
            )
        out = fapl_cli("db", "upgrade", "--db", url)
        assert out.returncode == 0, out.stderr
        assert current_revision(db) == head_revision()
        by_run = {j["args"]["run_id"]: j for j in queue_jobs(db)}
        assert {r: j["status"] for r, j in by_run.items()} == {1: "todo", 2: "doing", 4: "todo"}
        assert {r: j["queue_name"] for r, j in by_run.items()} == QUEUES
        for run_id, job in by_run.items():
            assert queue_job_id(db, run_id) == job["id"]
        assert queue_job_id(db, 3) is None

        # and they are claimed through it: the running one once its lease ran out
        with db.write() as session:
            assert jobs.claim_job(session, "w", actor_id=None, now=T0).id == 1
            assert jobs.claim_job(session, "w", actor_id=None, now=T0).id == 4
            assert jobs.claim_job(session, "w", actor_id=None, now=T0) is None
            later = T0 + timedelta(seconds=61)
            taken = jobs.claim_job(session, "w", actor_id=None, now=later, kind="fapl")
            assert taken.id == 2 and taken.attempt == 2
        assert [j["status"] for j in live(db, 2)] == ["doing"]


def test_the_procrastinate_schema_is_the_one_migration_0004_was_written_for():
    """A procrastinate release with a new schema migration needs a fapl revision applying
    it (and pyproject's range widened): until then this fails."""
    migrations = Path(procrastinate.__file__).parent / "sql" / "migrations"
    newest = max(p.name for p in migrations.glob("*.sql"))
    assert newest == PROCRASTINATE_SCHEMA_MIGRATION, (
        f"procrastinate's newest schema migration is {newest}; migration 0004 applied the "
        f"schema up to {PROCRASTINATE_SCHEMA_MIGRATION}: add a revision that applies the "
        "migrations after it (server/migrations/versions/) and update "
        "server.job_queue.PROCRASTINATE_SCHEMA_MIGRATION"
    )
