"""Fixtures for the labelling service's tests: real databases, real apps, real servers.

``db_url`` is parametrised over SQLite (a file in the test's tmp dir) and PostgreSQL (the
server named by ``FAPL_TEST_POSTGRES_URL``; every test gets its own fresh schema, dropped
afterwards). Without that variable the PostgreSQL cases are skipped, except under CI
(``CI=true``) where a missing PostgreSQL is a failure: the database layer must be tested on
both backends before it ships.
"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
import pytest
from private_postgres import PrivatePostgres, private_postgres_or_skip
from sqlalchemy import create_engine, inspect, select, text
from sqlalchemy.pool import NullPool
from store_backends import KINDS as STORE_KINDS
from store_backends import Backend, make_backend

from server import auth
from server.db import Database
from server.db.engine import normalise_url
from server.db.migrate import upgrade_sql
from server.db.models import Base

POSTGRES_ENV = "FAPL_TEST_POSTGRES_URL"
REPO = Path(__file__).resolve().parents[2]


def postgres_base_url() -> str:
    """The PostgreSQL to test against; skip (or fail under CI) when none is configured."""
    url = os.environ.get(POSTGRES_ENV)
    if url:
        return url
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(
            f"{POSTGRES_ENV} is not set but CI=true: the DB tests must run on PostgreSQL too "
            "(e.g. postgresql+psycopg://postgres@127.0.0.1:5432/test)"
        )
    pytest.skip(f"{POSTGRES_ENV} is not set")


@contextmanager
def fresh_postgres_schema() -> Iterator[str]:
    """A URL whose connections use a brand-new schema (search_path), dropped on exit."""
    base = normalise_url(postgres_base_url())
    name = f"fapl_test_{uuid.uuid4().hex[:16]}"
    admin = create_engine(base, poolclass=NullPool, isolation_level="AUTOCOMMIT")
    try:
        with admin.connect() as conn:
            conn.execute(text(f'CREATE SCHEMA "{name}"'))
        url = base.update_query_dict({"options": f"-csearch_path={name}"})
        yield url.render_as_string(hide_password=False)
    finally:
        with admin.connect() as conn:
            # Connections a crashed server left behind would hold locks on the schema.
            conn.execute(
                text(
                    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                    "WHERE pid <> pg_backend_pid() AND datname = current_database() "
                    "AND query ILIKE :pat"
                ),
                {"pat": f"%{name}%"},
            )
            conn.execute(text(f'DROP SCHEMA IF EXISTS "{name}" CASCADE'))
        admin.dispose()


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A URL of an empty database: a SQLite file, or a fresh PostgreSQL schema."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'fapl.sqlite3'}"
    else:
        with fresh_postgres_schema() as url:
            yield url


_MIGRATION_SQL: dict[str, str] = {}


def migrated(url: str) -> Database:
    """Open ``url`` (an empty database) and apply the shipped migrations to it.

    The migrations run as the SQL script Alembic renders from them (``fapl db upgrade
    --sql``), generated once per backend and session: the same DDL as the online path
    (``test_db`` checks both against the models), in one round trip instead of one per
    statement, which keeps a fresh database per test cheap.
    """
    db = Database(url)
    sql = _MIGRATION_SQL.get(db.dialect)
    if sql is None:
        sql = _MIGRATION_SQL[db.dialect] = upgrade_sql(db.dialect)
    raw = db.engine.raw_connection()
    try:
        if db.is_sqlite:
            raw.driver_connection.executescript(sql)
        else:
            with raw.cursor() as cursor:
                cursor.execute(sql)
            raw.commit()
    finally:
        raw.close()
    return db


@pytest.fixture
def database(db_url: str) -> Iterator[Database]:
    """A :class:`Database` at the current schema (migrated, not created from the models)."""
    db = migrated(db_url)
    yield db
    db.dispose()


class Clock:
    """A controllable clock for the app: ``clock()`` returns the time, ``advance()`` moves it."""

    def __init__(self, start: datetime | None = None) -> None:
        self.now = start or datetime(2026, 1, 1, 12, 0, tzinfo=UTC)

    def __call__(self) -> datetime:
        return self.now

    def advance(self, seconds: float) -> None:
        self.now += timedelta(seconds=seconds)


@pytest.fixture
def clock() -> Clock:
    return Clock()


def take_snapshot(db: Database) -> dict[str, list[tuple]]:
    """Every row of every table, sorted: compare two snapshots to prove nothing was written."""
    out = {}
    with db.read() as session:
        for table in Base.metadata.sorted_tables:
            rows = session.execute(select(table)).all()
            out[table.name] = sorted(tuple(map(repr, r)) for r in rows)
    return out


@pytest.fixture
def snapshot():
    """``snapshot(db)``: every row of every table, to prove a request wrote nothing."""
    return take_snapshot


def table_names(db: Database) -> set[str]:
    return set(inspect(db.engine).get_table_names())


@pytest.fixture
def tables():
    """``tables(db)``: the names of the tables in the database."""
    return table_names


def make_segments(n: int, *, prefix: str = "seg", run_id: int | None = None) -> list[dict]:
    """Segment registrations (API form) for ``n`` segments ``{prefix}-0 …``."""
    return [
        {
            "id": f"{prefix}-{i}",
            "run_id": run_id,
            "episode": i // 4,
            "source": "exploration",
            "start_step": 10 * (i % 4),
            "length": 10,
            "stats": {"ret": float(i)},
            "store_file": f"{prefix}.mcap",
        }
        for i in range(n)
    ]


@dataclass
class Api:
    """A TestClient over a real app, with an admin token and shortcuts for common calls."""

    client: object
    database: Database
    admin_token: str
    clock: Clock
    tokens: dict[str, str] = field(default_factory=dict)

    @staticmethod
    def auth(token: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {token}"}

    @property
    def admin(self) -> dict[str, str]:
        return self.auth(self.admin_token)

    def add_rater(self, name: str, role: str = "rater") -> dict[str, str]:
        """Create an account through the admin API; returns its auth headers."""
        r = self.client.post(
            "/api/v1/raters", json={"name": name, "role": role}, headers=self.admin
        )
        assert r.status_code == 201, r.text
        self.tokens[name] = r.json()["token"]
        return self.auth(self.tokens[name])

    def add_segments(self, n: int, prefix: str = "seg", run_id: int | None = None) -> list[str]:
        segs = make_segments(n, prefix=prefix, run_id=run_id)
        r = self.client.post("/api/v1/segments", json={"segments": segs}, headers=self.admin)
        assert r.status_code == 200, r.text
        return [s["id"] for s in segs]

    def add_queries(self, queries: list[dict]) -> list[int]:
        r = self.client.post("/api/v1/queries", json={"queries": queries}, headers=self.admin)
        assert r.status_code == 200, r.text
        return [q["id"] for q in r.json()["queries"]]

    def next_pair(self, headers: dict[str, str]) -> dict | None:
        r = self.client.post("/api/v1/pairs/next", headers=headers)
        assert r.status_code == 200, r.text
        return r.json()["pair"]

    def judge(self, headers: dict[str, str], pair: dict, label=1.0, ms: int = 1500):
        body = {
            "query_id": pair["query_id"],
            "label": label,
            "display_order": pair["display_order"],
            "time_to_decide_ms": ms,
        }
        return self.client.post("/api/v1/judgements", json=body, headers=headers)


@pytest.fixture
def make_api(database: Database, clock: Clock, tmp_path: Path):
    """Factory: ``make_api(**settings)`` → :class:`Api` over a fresh app on ``database``."""
    from fastapi.testclient import TestClient

    from server.api import create_app
    from server.settings import Settings

    clients = []

    def make(**overrides) -> Api:
        overrides.setdefault("store_dir", tmp_path / "store")
        settings = Settings.from_env({}, db_url=database.url.render_as_string(False), **overrides)
        app = create_app(settings, db=database, clock=clock)
        client = TestClient(app)
        client.__enter__()
        clients.append(client)
        with database.write() as session:
            _, token = auth.create_rater(session, f"admin-{len(clients)}", "admin", via="test")
        return Api(client=client, database=database, admin_token=token, clock=clock)

    yield make
    for client in clients:
        client.__exit__(None, None, None)


@pytest.fixture
def api(make_api) -> Api:
    """An :class:`Api` with the default settings except gold rate 0 (tests opt in)."""
    return make_api(gold_rate=0.0)


def seed_over_http(
    base_url: str, admin_token: str, *, n_queries: int, k: int, n_raters: int, prefix: str
) -> list[str]:
    """Through the HTTP API of a running server: register ``2 * n_queries`` segments and
    ``n_queries`` pairs needing ``k`` judgements each (a few priority ties on purpose: the
    order must still be deterministic), and create ``n_raters`` raters; returns their
    tokens."""
    import httpx

    headers = {"Authorization": f"Bearer {admin_token}"}
    with httpx.Client(base_url=base_url, headers=headers, timeout=30) as c:
        segs = [
            {
                "id": f"{prefix}{i}",
                "episode": i,
                "source": "exploration",
                "start_step": 0,
                "length": 10,
                "store_file": f"{prefix}.mcap",
            }
            for i in range(2 * n_queries)
        ]
        assert c.post("/api/v1/segments", json={"segments": segs}).status_code == 200
        queries = [
            {
                "segment_a": f"{prefix}{2 * i}",
                "segment_b": f"{prefix}{2 * i + 1}",
                "required_judgements": k,
                "priority": float(i % 7),
            }
            for i in range(n_queries)
        ]
        assert c.post("/api/v1/queries", json={"queries": queries}).status_code == 200
        tokens = []
        for i in range(n_raters):
            r = c.post("/api/v1/raters", json={"name": f"{prefix}-rater-{i:02d}"})
            assert r.status_code == 201, r.text
            tokens.append(r.json()["token"])
        return tokens


def store_pairs(
    api,
    store_dir: Path,
    *,
    pairs: int,
    k: int,
    seed: int,
    prefix: str = "s",
    priority: float = 0.0,
) -> dict:
    """As a trainer does: write ``2 * pairs`` random segments (``{prefix}0 …``) to the
    store in ``store_dir``, register them and the pairs (2i, 2i+1), each needing ``k``
    judgements, at ``priority``, through ``api`` (a :class:`server.client.ApiClient` with an
    admin token). Returns the segments by id."""
    import numpy as np

    from server.store import SegmentStore
    from server.store.synthetic import random_segment

    rng = np.random.default_rng(seed)
    segments = [
        random_segment(rng, length=12, n_humans=3, episode=i, segment_id=f"{prefix}{i}")
        for i in range(2 * pairs)
    ]
    api.register_stored(segments, SegmentStore(store_dir).write_segments(segments).name)
    api.register_queries(
        [
            {
                "segment_a": f"{prefix}{2 * i}",
                "segment_b": f"{prefix}{2 * i + 1}",
                "required_judgements": k,
                "priority": priority,
            }
            for i in range(pairs)
        ]
    )
    return {seg.segment_id: seg for seg in segments}


# -- a real `fapl serve` subprocess -------------------------------------------------------


def run_fapl(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """Run the real ``fapl`` command line in a subprocess."""
    return subprocess.run(
        [sys.executable, "-m", "fapl", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO,
        check=False,
    )


@pytest.fixture
def fapl_cli():
    """``fapl_cli(*args)``: run the real command line in a subprocess."""
    return run_fapl


@pytest.fixture
def served():
    """``with served(db_url, tmp_path, *flags) as s``: a real ``fapl serve`` subprocess."""
    return fapl_serve


@pytest.fixture(params=STORE_KINDS)
def store_backend(request, tmp_path) -> Iterator[Backend]:
    """An empty segment store root of each kind: a directory (plain path), ``file://`` and
    ``memory://`` (the fsspec code path of object storage); see :mod:`store_backends`."""
    yield from make_backend(request.param, tmp_path)


@pytest.fixture
def private_postgres() -> Iterator[PrivatePostgres]:
    """A PostgreSQL server of this test's own, started; the test may stop and start it
    (``private_postgres.stop()``, ``.start()``). Skipped where none can run, failed so
    under ``CI=true`` (see :mod:`private_postgres`)."""
    server = private_postgres_or_skip()
    try:
        yield server
    finally:
        server.close()


@pytest.fixture
def postgres_schema():
    """``with postgres_schema() as url``: a fresh PostgreSQL schema, dropped on exit."""
    return fresh_postgres_schema


@dataclass
class Served:
    """A running ``fapl serve`` process and an admin token for it."""

    base_url: str
    admin_token: str
    process: subprocess.Popen
    log: Path


@contextmanager
def fapl_serve(
    db_url: str,
    tmp_path: Path,
    *extra: str,
    startup_timeout: float = 60,
    admin_name: str = "root",
    log_name: str = "serve.log",
) -> Iterator[Served]:
    """Start ``fapl serve`` (which migrates the database) on a free loopback port, then
    create an admin account in the database, as ``fapl raters add`` would (that command is
    tested in test_auth; a subprocess per test would only add start-up time)."""
    log = tmp_path / log_name
    store = tmp_path / "store"
    store.mkdir(exist_ok=True)
    with open(log, "w") as log_file:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "fapl",
                "serve",
                "--db",
                db_url,
                "--store",
                str(store),
                "--host",
                "127.0.0.1",
                "--api-port",
                "0",
                *extra,
            ],
            stdout=subprocess.PIPE,
            stderr=log_file,
            text=True,
            cwd=REPO,
        )
    lines: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    try:
        base_url = None
        while base_url is None:
            try:
                line = lines.get(timeout=startup_timeout)
            except queue.Empty:
                raise AssertionError(f"fapl serve did not start; log:\n{log.read_text()}") from None
            if "listening on " in line:
                base_url = line.split("listening on ", 1)[1].split()[0]
        db = Database(db_url)
        try:
            with db.write() as session:
                _, token = auth.create_rater(session, admin_name, "admin", via="test")
        finally:
            db.dispose()
        yield Served(base_url=base_url, admin_token=token, process=proc, log=log)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


class Lines:
    """A process's output lines, read by a thread as they come."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.proc, self.lines, self._new = proc, [], threading.Condition()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._new:
                self.lines.append(line)
                self._new.notify_all()

    def text(self) -> str:
        return "".join(self.lines)

    def wait_for(self, needle: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        with self._new:
            while not any(needle in line for line in self.lines):
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._new.wait(0.2)):
                    raise AssertionError(f"no {needle!r} in:\n{self.text()}")
                self._new.wait(min(left, 0.2))


# -- every read route, after every accepted write --------------------------------------------


def read_every_route(api: Api) -> int:
    """GET every read route of the API for every object in the database, as admin: each
    must answer 200 with a body that parses (a segment registered but not in the store: 404).
    A write that was accepted must never leave a row some route cannot serve. Returns the
    number of requests made."""
    from server.db.models import Query, Run, Segment

    with api.database.read() as s:
        runs = list(s.scalars(select(Run.id)))
        queries = list(s.scalars(select(Query.id)))
        segments = list(s.scalars(select(Segment.id)))
    V = "/api/v1"
    paths = [f"{V}/me", f"{V}/me/progress", f"{V}/raters", f"{V}/jobs"]
    paths += [f"{V}/jobs?status={st}" for st in ("queued", "running", "done", "failed")]
    paths += [f"{V}/jobs/{i}" for i in runs] + [f"{V}/runs/{i}/status" for i in runs]
    paths += [f"{V}/queries/{i}" for i in queries]
    paths += [f"{V}/judgements?after=0&limit=10000", f"{V}/audit?after=0&limit=1000"]
    paths += [f"{V}/judgements?run_id={i}" for i in runs]
    paths += [f"{V}/gold-agreement", f"{V}/gold-agreement?as_of=0"]
    paths += [f"{V}/admin/agreement?metric={m}" for m in ("interval", "nominal", "ordinal")]
    paths += [
        f"{V}/admin/export?table={t}&format={f}"
        for t in ("judgements", "pairs", "metadata")
        for f in ("jsonl", "parquet")
    ]
    from urllib.parse import quote

    records = [f"{V}/segments/{quote(i, safe='')}/records" for i in segments]
    for path in paths + records:
        r = api.client.get(path, headers=api.admin)
        allowed = (200, 404) if path in records else (200,)
        assert r.status_code in allowed, (path, r.status_code, r.text[:500])
        if r.status_code == 200 and r.headers["content-type"].startswith("application/json"):
            r.json()
    return len(paths) + len(records)


@pytest.fixture
def read_everything():
    """``read_everything(api)``: every read route answers (see :func:`read_every_route`)."""
    return read_every_route


@pytest.fixture
def service(db_url: str, tmp_path: Path, served) -> Iterator[tuple[Served, httpx.Client, Path]]:
    """A served service, an admin client of it and a file holding the admin token (what
    ``fapl worker --token-file`` reads). Modules with a ``service`` fixture of their own
    use theirs."""
    with served(db_url, tmp_path) as s:
        token_file = tmp_path / "token"
        token_file.write_text(s.admin_token)
        headers = {"Authorization": f"Bearer {s.admin_token}"}
        with httpx.Client(base_url=s.base_url, headers=headers, timeout=30) as c:
            yield s, c, token_file
