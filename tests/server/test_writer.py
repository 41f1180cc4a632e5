"""The database's single writer: async group commit (on SQLite in the event loop's thread),
failure isolation, retries, its exclusion with write(), and Prepared statements.

Everything runs on SQLite and on the real PostgreSQL (``database`` fixture)."""

from __future__ import annotations

import asyncio
import subprocess
import sys
import threading
import time
from datetime import UTC, datetime

import pytest
from sqlalchemy import bindparam, event, func, insert, select
from sqlalchemy.exc import IntegrityError

from server.db import Database, upgrade
from server.db.engine import MAX_RETRIES, Prepared, WriteConnection
from server.db.models import AuditLog, Rater, UTCDateTime

_AT = datetime(2026, 1, 2, 3, 4, 5, 678901, tzinfo=UTC)
_ADD_AUDIT = Prepared(
    insert(AuditLog)
    .values(
        action=bindparam("p_action"),
        target=bindparam("p_target"),
        details={},
        at=bindparam("p_at", type_=UTCDateTime()),
    )
    .returning(AuditLog.id, AuditLog.at)
)
_AUDIT_BY_TARGET = Prepared(
    select(AuditLog.id, AuditLog.action, AuditLog.at, AuditLog.actor_id).where(
        AuditLog.target == bindparam("p_target")
    )
)


def _targets(db: Database) -> set[str]:
    with db.read() as s:
        return set(s.scalars(select(AuditLog.target)))


def _add(target: str, fail: bool = False):
    def job(conn: WriteConnection):
        row = _ADD_AUDIT.first(conn, {"p_action": "w", "p_target": target, "p_at": _AT})
        if fail:
            raise ValueError(f"job {target} fails after writing")
        return row.id

    return job


def test_async_jobs_share_commits_and_fail_alone(database):
    """Concurrent coroutines' orm=False jobs: a failing job's write is undone and its caller
    gets its exception; every other job is committed before its caller resumes."""
    commits = [0]
    event.listen(database.engine, "commit", lambda _c: commits.__setitem__(0, commits[0] + 1))

    async def one(i: int):
        try:
            new_id = await database.run_write_async(_add(f"a{i}", fail=i % 5 == 4), orm=False)
        except ValueError as exc:
            return exc
        assert f"a{i}" in _targets(database)  # durable (committed) before we resumed
        return new_id

    async def main():
        return await asyncio.gather(*(one(i) for i in range(40)))

    results = asyncio.run(main())
    for i, got in enumerate(results):
        if i % 5 == 4:
            assert isinstance(got, ValueError) and f"a{i}" in str(got)
        else:
            assert isinstance(got, int)
    assert _targets(database) == {f"a{i}" for i in range(40) if i % 5 != 4}
    oks = [r for r in results if isinstance(r, int)]
    assert len(set(oks)) == len(oks)
    if database.is_postgresql:
        assert commits[0] < 40  # the thread writer batches too
    # (SQLite's loop writer commits on the raw connection: see the next test.)


def test_sqlite_loop_writer_batches_commits(tmp_path, monkeypatch):
    from server.db import engine

    sizes: list[int] = []
    run_batch = engine._LoopWriter._run_batch

    async def recording(self, batch):
        sizes.append(len(batch))
        await run_batch(self, batch)

    monkeypatch.setattr(engine._LoopWriter, "_run_batch", recording)
    db = Database(f"sqlite:///{tmp_path / 'b.sqlite3'}")
    upgrade(db)

    async def main():
        # 30 coroutines queue their jobs before the loop writer runs: one transaction.
        return await asyncio.gather(
            *(db.run_write_async(_add(f"b{i}"), orm=False) for i in range(30))
        )

    try:
        ids = asyncio.run(main())
        assert sizes == [30]
        assert sorted(ids) == list(range(min(ids), min(ids) + 30))
        assert _targets(db) == {f"b{i}" for i in range(30)}
    finally:
        db.dispose()


def test_prepared_statements_convert_types_like_sqlalchemy(database):
    with database.write() as s:
        s.add(Rater(name="p", role="rater", token_hash="x" * 64, disabled=True, created_at=_AT))
    new = database.run_write(_add("types"), orm=False)
    with database.read() as s:
        (row,) = _AUDIT_BY_TARGET.rows(s, {"p_target": "types"})
        orm_row = s.get(AuditLog, new)
        assert row.id == new and row.action == "w" and row.actor_id is None
        assert row.at == _AT == orm_row.at and row.at.tzinfo is not None
        flag = Prepared(select(Rater.disabled).where(Rater.name == bindparam("p")))
        assert flag.scalar(s, {"p": "p"}) is True
        assert _AUDIT_BY_TARGET.first(s, {"p_target": "none"}) is None
        assert _AUDIT_BY_TARGET.scalar(s, {"p_target": "none"}) is None
        with pytest.raises(KeyError, match="p_target"):
            _AUDIT_BY_TARGET.rows(s)


def test_prepared_statements_raise_sqlalchemy_errors(database):
    dup = Prepared(
        insert(Rater).values(
            name=bindparam("p_name"),
            role="rater",
            token_hash=bindparam("p_hash"),
            disabled=False,
            created_at=bindparam("p_at", type_=UTCDateTime()),
        )
    )
    params = {"p_name": "twice", "p_hash": "y" * 64, "p_at": _AT}
    database.run_write(lambda c: dup.rows(c, params), orm=False)
    with pytest.raises(IntegrityError):
        database.run_write(lambda c: dup.rows(c, params), orm=False)
    with database.read() as s:
        assert s.scalar(select(func.count(Rater.id))) == 1


def test_prepared_refuses_expanding_parameters():
    from sqlalchemy.dialects import sqlite

    stmt = Prepared(select(AuditLog.id).where(AuditLog.id.in_(bindparam("ids", expanding=True))))
    with pytest.raises(ValueError, match="expanding"):
        stmt.sql(sqlite.dialect())


class _Deadlock(Exception):
    """What psycopg raises when PostgreSQL picks this transaction as a deadlock victim."""

    sqlstate = "40P01"


def test_retryable_errors_are_retried_then_reported(database):
    attempts = {"flaky": 0, "doomed": 0}

    def flaky(conn):
        attempts["flaky"] += 1
        if attempts["flaky"] < 3:
            raise _Deadlock("deadlock detected")
        return _add("flaky")(conn)

    def doomed(_conn):
        attempts["doomed"] += 1
        raise _Deadlock("deadlock detected")

    assert isinstance(database.run_write(flaky, orm=False), int)
    assert attempts["flaky"] == 3 and "flaky" in _targets(database)
    with pytest.raises(_Deadlock):
        database.run_write(doomed, orm=False)
    assert attempts["doomed"] == MAX_RETRIES + 1


def test_a_job_cannot_call_the_writer(database):
    def nested(session):
        return database.run_write(lambda s: None)

    with pytest.raises(RuntimeError, match="deadlock"):
        database.run_write(nested)


def test_the_writer_restarts_after_dispose(database):
    assert isinstance(database.run_write(_add("before"), orm=False), int)
    database.dispose()
    assert database._writer is None
    assert isinstance(database.run_write(_add("after"), orm=False), int)
    assert {"before", "after"} <= _targets(database)


def test_sqlite_loop_writer_and_write_never_overlap(tmp_path):
    """write() in threads and the loop writer's batches take turns: one writer."""
    db = Database(f"sqlite:///{tmp_path / 'o.sqlite3'}")
    upgrade(db)
    active, overlaps, guard = [0], [0], threading.Lock()

    def enter():
        with guard:
            active[0] += 1
            overlaps[0] += active[0] > 1

    def leave():
        with guard:
            active[0] -= 1

    def tracked(target):
        def job(conn):
            enter()
            try:
                return _add(target)(conn)
            finally:
                leave()

        return job

    def thread_writer(k):
        for i in range(15):
            with db.write() as s:
                enter()
                s.add(AuditLog(action="t", target=f"t{k}:{i}", details={}, at=_AT))
                s.flush()
                time.sleep(0.0005)
                leave()

    async def main():
        await asyncio.gather(
            *(db.run_write_async(tracked(f"l{i}"), orm=False) for i in range(60)),
            *(asyncio.to_thread(thread_writer, k) for k in range(3)),
        )

    try:
        asyncio.run(main())
        assert overlaps[0] == 0
        assert len(_targets(db)) == 60 + 3 * 15
    finally:
        db.dispose()


def test_sqlite_loop_writer_waits_for_another_process_off_the_loop(tmp_path):
    """While another process holds SQLite's write lock, the loop keeps serving (the wait for
    the lock happens in the commit thread) and the job commits once the lock is free."""
    path = tmp_path / "x.sqlite3"
    db = Database(f"sqlite:///{path}")
    upgrade(db)
    script = (
        "import sys; from server.db import Database; from server.db.models import AuditLog;"
        "from datetime import datetime, UTC;"
        f"db = Database('sqlite:///{path}');"
        "w = db.write(); s = w.__enter__();"
        "s.add(AuditLog(action='other', target='p', details={}, at=datetime.now(UTC)));"
        "s.flush(); print('locked', flush=True); sys.stdin.readline(); w.__exit__(None, None, None)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )

    async def main():
        ticks = 0
        job = asyncio.ensure_future(db.run_write_async(_add("mine"), orm=False))
        release_at = asyncio.get_running_loop().time() + 0.5
        while not job.done():
            await asyncio.sleep(0.01)
            ticks += 1
            if ticks and asyncio.get_running_loop().time() > release_at and proc.stdin:
                proc.stdin.write("\n")
                proc.stdin.close()
                proc.stdin = None
        await job
        return ticks

    try:
        assert proc.stdout.readline().strip() == "locked"
        ticks = asyncio.run(main())
        assert ticks >= 5  # the loop kept running while the job waited for the lock
        assert proc.wait(timeout=10) == 0
        assert _targets(db) == {"p", "mine"}
    finally:
        if proc.poll() is None:
            proc.kill()
        db.dispose()


def test_mixed_orm_and_core_jobs_fail_alone(database):
    """ORM and Core jobs interleaved in the writer's batches: a failing one of either kind
    undoes only its own writes, never a neighbour's."""

    def orm_job(target: str, fail: bool):
        def job(session):
            session.add(AuditLog(action="o", target=target, details={}, at=_AT))
            session.flush()
            if fail:
                raise ValueError(f"job {target} fails after writing")
            return target

        return job

    start = threading.Barrier(8)
    results: dict[str, object] = {}

    def worker(k: int) -> None:
        start.wait()
        for i in range(12):
            target, fail = f"m{k}:{i}", (i + k) % 3 == 0
            job = orm_job(target, fail) if (i + k) % 2 else _add(target, fail)
            try:
                results[target] = database.run_write(job, orm=bool((i + k) % 2))
            except ValueError as exc:
                results[target] = exc

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    failed = {t for t, r in results.items() if isinstance(r, ValueError)}
    assert failed == {f"m{k}:{i}" for k in range(8) for i in range(12) if (i + k) % 3 == 0}
    assert _targets(database) == set(results) - failed


def test_several_event_loops_share_one_database(database):
    """Two servers' loops in one process (or test clients): each gets its own loop writer
    (SQLite) and every job still commits once; a closed loop's writer is let go."""

    def run_loop(k: int) -> list[int]:
        async def main():
            return await asyncio.gather(
                *(database.run_write_async(_add(f"e{k}:{i}"), orm=False) for i in range(20))
            )

        return asyncio.run(main())

    threads_out: dict[int, list[int]] = {}
    threads = [
        threading.Thread(target=lambda k=k: threads_out.__setitem__(k, run_loop(k)))
        for k in range(3)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    run_loop(3)  # a fourth loop, after the others closed
    ids = [i for out in threads_out.values() for i in out]
    assert len(ids) == len(set(ids)) == 60
    assert _targets(database) == {f"e{k}:{i}" for k in range(4) for i in range(20)}
    if database.is_sqlite:
        assert len(database._loop_writers) == 1  # the closed loops' writers were let go


_ADD_RATER = Prepared(
    insert(Rater)
    .values(
        name=bindparam("p_name"),
        role="rater",
        token_hash=bindparam("p_hash"),
        disabled=False,
        created_at=bindparam("p_at", type_=UTCDateTime()),
    )
    .returning(Rater.id)
)


def test_a_statement_the_database_refuses_fails_only_its_job(database):
    """A UNIQUE violation in one job of a batch: that job gets the IntegrityError, the jobs
    before and after it in the same batch commit. On PostgreSQL the batch runs in pipeline
    mode, so the error must be attributed to the statement that caused it and the
    transaction must be recovered (ROLLBACK TO SAVEPOINT) for the jobs after it."""

    def add_rater(name: str, digest: str):
        def job(conn):
            return _ADD_RATER.scalar(conn, {"p_name": name, "p_hash": digest, "p_at": _AT})

        return job

    async def main():
        jobs = []
        for i in range(30):
            name = "dup" if i % 10 == 5 else f"u{i}"  # "dup" three times: two must fail
            jobs.append(database.run_write_async(add_rater(name, f"h{i}"), orm=False))
            jobs.append(database.run_write_async(_add(f"after{i}"), orm=False))
        return await asyncio.gather(*jobs, return_exceptions=True)

    results = asyncio.run(main())
    failed = [r for r in results if isinstance(r, BaseException)]
    assert len(failed) == 2 and all(isinstance(r, IntegrityError) for r in failed), failed
    assert _targets(database) == {f"after{i}" for i in range(30)}
    with database.read() as s:
        names = sorted(s.scalars(select(Rater.name)))
    assert names == sorted(["dup"] + [f"u{i}" for i in range(30) if i % 10 != 5])
