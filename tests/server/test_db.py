"""The preference DB on SQLite and PostgreSQL: migrations, constraints, ids, the single writer."""

from __future__ import annotations

import threading
import time
from datetime import UTC, datetime, timedelta

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import delete, func, select, text
from sqlalchemy.exc import IntegrityError, StatementError

from server.db import Database, check_schema, current_revision, head_revision, upgrade
from server.db.engine import normalise_url
from server.db.migrate import include_name
from server.db.models import AuditLog, Base, Judgement, Query, Rater, Segment
from server.errors import SchemaNotReady

T0 = datetime(2026, 1, 1, tzinfo=UTC)
# procrastinate's tables (PostgreSQL's job queue) are in the database but not in the models.
COMPARE = {"compare_type": True, "include_name": include_name}


def _seed(db: Database) -> tuple[int, int, int]:
    """Two raters, two segments and one query; returns (rater1, rater2, query) ids."""
    with db.write() as s:
        r1 = Rater(name="a", role="rater", token_hash="1" * 64, created_at=T0)
        r2 = Rater(name="b", role="rater", token_hash="2" * 64, created_at=T0)
        s.add_all([r1, r2])
        for sid in ("x", "y"):
            s.add(
                Segment(id=sid, episode=0, source="policy", start_step=0, length=5, store_file="f")
            )
        s.flush()
        q = Query(segment_a_id="x", segment_b_id="y", required_judgements=2)
        s.add(q)
        s.flush()
        return r1.id, r2.id, q.id


def _judgement(query_id: int, rater_id: int, preference: float = 1.0, order: str = "AB"):
    return Judgement(
        query_id=query_id,
        rater_id=rater_id,
        preference=preference,
        display_order=order,
        time_to_decide_ms=10,
        created_at=T0,
    )


def test_migrations_create_exactly_the_models(db_url, tables):
    db = Database(db_url)
    try:
        assert current_revision(db) is None
        with pytest.raises(SchemaNotReady, match="fapl db upgrade"):
            check_schema(db)
        assert upgrade(db) == head_revision()
        assert upgrade(db) == head_revision()  # idempotent
        check_schema(db)
        assert tables(db) >= {t.name for t in Base.metadata.sorted_tables}
        with db.engine.connect() as conn:
            diff = compare_metadata(MigrationContext.configure(conn, opts=COMPARE), Base.metadata)
        assert diff == []
    finally:
        db.dispose()


def test_the_migration_sql_script_builds_the_same_schema(database, fapl_cli):
    """The fixtures' databases come from the rendered SQL script (`fapl db upgrade --sql`)."""
    check_schema(database)
    with database.engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn, opts=COMPARE), Base.metadata)
    assert diff == []
    out = fapl_cli("db", "upgrade", "--sql", "--db", database.url.render_as_string(False))
    assert out.returncode == 0, out.stderr
    assert "CREATE TABLE judgements" in out.stdout and "alembic_version" in out.stdout


def test_judgement_unique_per_query_and_rater(database):
    r1, r2, q = _seed(database)
    with database.write() as s:
        s.add_all([_judgement(q, r1), _judgement(q, r2, 0.0)])
    with pytest.raises(IntegrityError), database.write() as s:
        s.add(_judgement(q, r1, 0.5))
    with database.read() as s:
        assert s.scalar(select(func.count(Judgement.id))) == 2


@pytest.mark.parametrize(
    "field, value",
    [("preference", 0.7), ("preference", -1.0), ("display_order", "LR"), ("time_to_decide_ms", -5)],
)
def test_judgement_check_constraints(database, field, value):
    r1, _, q = _seed(database)
    j = _judgement(q, r1)
    setattr(j, field, value)
    with pytest.raises(IntegrityError), database.write() as s:
        s.add(j)


def test_foreign_keys_are_enforced(database):
    r1, _, _ = _seed(database)
    with pytest.raises(IntegrityError), database.write() as s:
        s.add(_judgement(9999, r1))


def test_query_constraints(database):
    _seed(database)
    bad = [
        Query(segment_a_id="x", segment_b_id="x"),
        Query(segment_a_id="x", segment_b_id="y", required_judgements=0),
        Query(segment_a_id="x", segment_b_id="y", is_gold=True),  # gold needs its answer
        Query(segment_a_id="x", segment_b_id="y", gold_preference=1.0),  # answer needs gold
        Query(segment_a_id="x", segment_b_id="y", status="pending"),
    ]
    for q in bad:
        with pytest.raises(IntegrityError), database.write() as s:
            s.add(q)


def test_judgement_ids_only_grow(database):
    """The trainer's cursor: ids increase and are never reused, even after a delete."""
    r1, r2, q = _seed(database)
    with database.write() as s:
        s.add(_judgement(q, r1))
    with database.write() as s:
        s.add(_judgement(q, r2))
    with database.read() as s:
        first = list(s.scalars(select(Judgement.id).order_by(Judgement.id)))
    assert first[0] < first[1]
    with database.write() as s:
        s.execute(delete(Judgement).where(Judgement.id == first[1]))
    with database.write() as s:
        j = _judgement(q, r2)
        s.add(j)
        s.flush()
        assert j.id > first[1]


def test_datetimes_are_aware_utc(database):
    r1, _, _ = _seed(database)
    local = datetime(2026, 3, 1, 14, 30, tzinfo=UTC).astimezone(
        __import__("datetime").timezone(timedelta(hours=5))
    )
    with database.write() as s:
        s.add(AuditLog(actor_id=r1, action="x", target="t", details={"k": [1, 2]}, at=local))
    with database.read() as s:
        row = s.scalar(select(AuditLog))
    assert row.at == local and row.at.tzinfo is not None and row.at.utcoffset() == timedelta(0)
    assert row.details == {"k": [1, 2]}
    with pytest.raises(StatementError, match="naive datetime"), database.write() as s:
        s.add(AuditLog(action="x", target="t", at=datetime(2026, 1, 1)))


def test_sqlite_connection_settings(tmp_path):
    db = Database(f"sqlite:///{tmp_path / 'p.sqlite3'}", sqlite_synchronous="NORMAL")
    try:
        with db.engine.connect() as conn:
            assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
            assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
            assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar() == 30_000
            assert conn.exec_driver_sql("PRAGMA synchronous").scalar() == 1  # NORMAL
    finally:
        db.dispose()


@pytest.mark.parametrize(
    "url, message",
    [
        ("sqlite://", "in-memory"),
        ("sqlite:///:memory:", "in-memory"),
        ("mysql://u@h/db", "unsupported database URL"),
        ("sqlite:////no/such/dir/x.sqlite3", "does not exist"),
        ("::not a url::", "cannot parse"),
    ],
)
def test_bad_urls_are_named(url, message):
    with pytest.raises(ValueError, match=message):
        Database(url)


def test_bare_postgresql_url_uses_psycopg3():
    assert normalise_url("postgresql://u@h:5432/db").drivername == "postgresql+psycopg"
    assert normalise_url("postgres://u@h/db").drivername == "postgresql+psycopg"


def test_sqlite_writes_are_serialised_in_process(tmp_path):
    """One writer: concurrent write transactions never overlap and never see
    'database is locked', while readers keep reading."""
    db = Database(f"sqlite:///{tmp_path / 'w.sqlite3'}")
    upgrade(db)
    active, overlaps, errors = [0], [0], []
    guard = threading.Lock()

    def writer(k: int) -> None:
        try:
            for i in range(25):
                with db.write() as s:
                    with guard:
                        active[0] += 1
                        overlaps[0] += active[0] > 1
                    s.add(AuditLog(action="w", target=f"{k}:{i}", details={}))
                    s.flush()
                    time.sleep(0.0005)
                    with guard:
                        active[0] -= 1
        except Exception as exc:  # reported below, never swallowed
            errors.append(exc)

    def reader() -> None:
        try:
            for _ in range(50):
                with db.read() as s:
                    s.scalar(select(func.count(AuditLog.id)))
        except Exception as exc:
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(k,)) for k in range(8)]
    threads += [threading.Thread(target=reader) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    try:
        assert errors == []
        assert overlaps[0] == 0
        with db.read() as s:
            assert s.scalar(select(func.count(AuditLog.id))) == 8 * 25
    finally:
        db.dispose()


def test_sqlite_write_from_another_process_waits_instead_of_failing(tmp_path):
    """A second process (e.g. `fapl raters add` while the server runs) waits for the
    busy timeout rather than failing with 'database is locked'."""
    import subprocess
    import sys

    path = tmp_path / "x.sqlite3"
    db = Database(f"sqlite:///{path}")
    upgrade(db)
    script = (
        "import sys; from server.db import Database; from server.db.models import AuditLog;"
        f"db = Database('sqlite:///{path}');"
        "w = db.write(); s = w.__enter__(); s.add(AuditLog(action='other', target='p', details={}));"
        "s.flush(); print('locked', flush=True); sys.stdin.readline(); w.__exit__(None, None, None)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "locked"  # the other process holds the lock
        timer = threading.Timer(0.5, lambda: (proc.stdin.write("\n"), proc.stdin.flush()))
        timer.start()
        with db.write() as s:  # blocks until the other process commits, then succeeds
            s.add(AuditLog(action="mine", target="p", details={}))
        timer.join()
        assert proc.wait(timeout=10) == 0
        with db.read() as s:
            assert sorted(s.scalars(select(AuditLog.action))) == ["mine", "other"]
    finally:
        if proc.poll() is None:
            proc.kill()
        db.dispose()


@pytest.mark.postgres
def test_each_postgres_test_gets_a_fresh_schema_that_is_dropped(postgres_schema):
    with postgres_schema() as url:
        db = Database(url)
        try:
            upgrade(db)
            with db.engine.connect() as conn:
                schema = conn.execute(text("SELECT current_schema()")).scalar()
                assert conn.execute(text("SELECT count(*) FROM raters")).scalar() == 0
        finally:
            db.dispose()
    assert schema.startswith("fapl_test_")
    admin = Database(url.split("?")[0])
    try:
        with admin.engine.connect() as conn:
            left = conn.execute(
                text("SELECT count(*) FROM information_schema.schemata WHERE schema_name = :s"),
                {"s": schema},
            ).scalar()
        assert left == 0
    finally:
        admin.dispose()


def test_group_commit_batches_jobs_and_isolates_failures(database):
    """run_write: concurrent jobs share commits (SQLite), a failing job rolls back alone
    and its caller gets its exception; every other job's write is kept."""
    from sqlalchemy import event

    commits = [0]
    event.listen(database.engine, "commit", lambda conn: commits.__setitem__(0, commits[0] + 1))
    results: dict[tuple[int, int], object] = {}
    start = threading.Barrier(12)

    def job(k: int, i: int):
        def fn(session):
            session.add(AuditLog(action="g", target=f"{k}:{i}", details={}))
            session.flush()
            if i % 4 == 3:
                raise ValueError(f"job {k}:{i} fails after writing")
            return f"ok {k}:{i}"

        return fn

    def worker(k: int) -> None:
        start.wait()
        for i in range(12):
            try:
                results[k, i] = database.run_write(job(k, i))
            except ValueError as exc:
                results[k, i] = exc

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(12)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for (k, i), got in results.items():
        if i % 4 == 3:
            assert isinstance(got, ValueError) and f"{k}:{i}" in str(got)
        else:
            assert got == f"ok {k}:{i}"
    with database.read() as s:
        kept = set(s.scalars(select(AuditLog.target)))
    assert kept == {f"{k}:{i}" for k in range(12) for i in range(12) if i % 4 != 3}
    if database.is_sqlite:
        assert commits[0] < 12 * 12  # jobs shared commits
