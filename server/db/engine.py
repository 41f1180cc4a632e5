"""The database handle: one URL-chosen engine, read sessions, and the single writer.

- ``sqlite:///PATH`` (the default): WAL journal (readers never block the writer), foreign keys
  on, a busy timeout for writers in *other* processes (e.g. ``fapl raters add`` while the
  server runs) and, inside this process, **one writer** (below), so concurrent raters never
  race for SQLite's write lock and never see "database is locked". Write transactions start
  with ``BEGIN IMMEDIATE``.
- ``postgresql+psycopg://…`` for deployments: a connection pool, READ COMMITTED
  transactions; the assignment code takes row locks (``FOR UPDATE [SKIP LOCKED]``) so that
  several processes may write at once.

Use :meth:`Database.read` for queries, and :meth:`Database.run_write` /
:meth:`Database.run_write_async` (or the :meth:`Database.write` context manager) for
anything that changes rows.

The writer and group commit
---------------------------
:meth:`run_write` and :meth:`run_write_async` hand their job to one writer thread per
:class:`Database`. The writer takes every job queued so far (at most
:data:`MAX_GROUP_COMMIT`), runs each inside its own SAVEPOINT in one transaction (a failing
job rolls back alone, exactly as if it had had its own transaction), COMMITs once and only
then hands each job its result. So a caller never sees a result before the commit that made
it durable, and with ``synchronous=FULL`` one fsync serves a whole batch instead of one per
judgement. On PostgreSQL a batch of ``orm=False`` jobs runs without savepoints first (each
is a round trip); only a batch in which a job failed is rolled back and run again, each job
in its savepoint. Async callers (the hot API routes) await the result without occupying a thread.

On SQLite, the Core-only (``orm=False``) jobs of coroutines are batched the same way but
run by the event loop itself (:class:`_LoopWriter`), with only the COMMIT in a thread: in a
writer thread, every SQLite statement released the GIL and then waited for the loop's thread
to hand it back. Both writers (and :meth:`Database.write`) take one lock per transaction,
so there is still exactly one writer.

On PostgreSQL the same writer serves the process: its transactions never wait for each other
on row locks or the judgement-order lock (``server.assignment``), hold those locks only for
one batch, and share commits. The locks still order writers of *other* processes; a job that
loses a deadlock or serialisation race against one of them is run again in the next batch.

:class:`Prepared` runs a Core statement on the DB-API connection directly: the hot
assignment statements spend less time in SQLAlchemy's execution machinery than in SQL.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import contextlib
import queue
import sqlite3
import threading
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any, TypeVar

from sqlalchemy import __version__ as sqlalchemy_version
from sqlalchemy import create_engine, event
from sqlalchemy.engine import URL, Connection, Dialect, Engine, make_url
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from server.settings import SQLITE_SYNCHRONOUS

SQLITE_BUSY_TIMEOUT_MS = 30_000
# At most this many jobs share one commit (bounds the latency a batch adds).
MAX_GROUP_COMMIT = 64
# PostgreSQL: every batch of the writer first takes this transaction-level advisory lock, so
# the batches of all server processes on one database take turns, as SQLite's one writer
# does. Without it, two processes' batches deadlocked (one held the judgement-order lock of
# server.assignment, the same key, while waiting for a row the other had locked for a lease)
# and waited out PostgreSQL's deadlock_timeout (1 s) before one was retried.
BATCH_LOCK_KEY = 0x66AB_0001
BATCH_LOCK_SQL = f"SELECT pg_advisory_xact_lock({BATCH_LOCK_KEY})"
# PostgreSQL errors that mean "run this again": deadlock_detected, serialization_failure.
RETRYABLE_SQLSTATES = frozenset({"40P01", "40001"})
MAX_RETRIES = 5

T = TypeVar("T")


class WriteJob:
    """One queued write and, once run, its outcome.

    ``orm=True``: ``fn`` gets a Session and may use the ORM unit of work (``session.add``,
    flush); it runs in a Session savepoint (``begin_nested``), which also forgets its objects
    if it fails. ``orm=False``: ``fn`` gets a :class:`WriteConnection` and runs
    :class:`Prepared` statements only; it gets a cheaper raw SAVEPOINT (and on SQLite may
    run on the event loop).
    """

    __slots__ = ("fn", "orm", "value", "error", "retries", "event", "loop", "future")

    def __init__(self, fn: Callable[[Any], Any], orm: bool) -> None:
        self.fn = fn
        self.orm = orm
        self.value: Any = None
        self.error: BaseException | None = None
        self.retries = 0
        self.event: threading.Event | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.future: asyncio.Future | None = None


_STOP = object()


def normalise_url(url: str | URL) -> URL:
    """Parse a database URL, mapping bare ``postgresql://`` / ``postgres://`` to psycopg 3.

    Raises ValueError for anything but a SQLite file or PostgreSQL URL, naming the URL.
    """
    try:
        parsed = make_url(url) if isinstance(url, str) else url
    except Exception as exc:  # sqlalchemy raises ArgumentError with a terse message
        raise ValueError(
            f"cannot parse database URL {str(url)!r}: expected sqlite:///PATH or "
            "postgresql+psycopg://USER@HOST:PORT/DB"
        ) from exc
    if parsed.drivername in ("postgresql", "postgres"):
        parsed = parsed.set(drivername="postgresql+psycopg")
    backend = parsed.get_backend_name()
    if backend == "sqlite":
        if parsed.database in (None, "", ":memory:") or (parsed.database or "").startswith(
            "file::memory:"
        ):
            raise ValueError(
                f"database URL {parsed.render_as_string(hide_password=True)!r} is an in-memory "
                "SQLite database; the service needs a file (sqlite:///path/to/fapl.sqlite3) "
                "so that every connection sees the same data"
            )
    elif backend != "postgresql":
        raise ValueError(
            f"unsupported database URL {parsed.render_as_string(hide_password=True)!r}: "
            "expected sqlite:///PATH or postgresql+psycopg://USER@HOST:PORT/DB"
        )
    return parsed


class Database:
    """An engine, its session factories and the writer thread for one database URL.

    Parameters
    ----------
    url:
        ``sqlite:///relative/or/absolute/path`` or ``postgresql+psycopg://…``.
    sqlite_synchronous:
        SQLite's ``PRAGMA synchronous``. "FULL" (default) fsyncs the WAL on every commit, so
        an acknowledged judgement survives a power cut; "NORMAL" is faster and survives a
        crash of the process but not of the machine.
    pool_size, max_overflow:
        Connection pool bounds (readers, the writer, and :meth:`write` callers). The
        service's writes go through one connection, so the pool only has to cover
        concurrent reads: token look-ups that miss the cache, progress, the trainer's polls.
    """

    def __init__(
        self,
        url: str | URL,
        *,
        sqlite_synchronous: str = "FULL",
        pool_size: int = 10,
        max_overflow: int = 20,
        echo: bool = False,
    ) -> None:
        self.url = normalise_url(url)
        self.dialect = self.url.get_backend_name()
        if self.dialect == "sqlite":
            if sqlite_synchronous.upper() not in SQLITE_SYNCHRONOUS:
                raise ValueError(
                    f"sqlite_synchronous={sqlite_synchronous!r}: expected one of "
                    f"{', '.join(SQLITE_SYNCHRONOUS)}"
                )
            parent = Path(self.url.database).expanduser().resolve().parent
            if not parent.is_dir():
                raise ValueError(
                    f"database URL {str(self.url)!r}: directory {str(parent)!r} does not exist"
                )
            self.engine = create_engine(
                self.url,
                echo=echo,
                pool_size=pool_size,
                max_overflow=max_overflow,
                connect_args={"timeout": SQLITE_BUSY_TIMEOUT_MS / 1000, "check_same_thread": False},
            )
            _configure_sqlite(self.engine, sqlite_synchronous.upper())
            # Held by the writer thread for each batch and by write() callers: one writer.
            self._write_lock: threading.Lock | None = threading.Lock()
        else:
            self.engine = create_engine(
                self.url,
                echo=echo,
                pool_size=pool_size,
                max_overflow=max_overflow,
                pool_pre_ping=True,
            )
            self._write_lock = None
        # Sessions on this option-engine begin with BEGIN IMMEDIATE on SQLite (see below).
        self._write_engine = self.engine.execution_options(fapl_write=True)
        self._read_sessions = sessionmaker(bind=self.engine, expire_on_commit=False)
        self._write_sessions = sessionmaker(bind=self._write_engine, expire_on_commit=False)
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()  # WriteJob or _STOP
        self._writer: threading.Thread | None = None
        self._writer_start = threading.Lock()
        self._loop_writers: dict[asyncio.AbstractEventLoop, _LoopWriter] = {}

    @property
    def is_sqlite(self) -> bool:
        return self.dialect == "sqlite"

    @property
    def is_postgresql(self) -> bool:
        return self.dialect == "postgresql"

    @contextmanager
    def read(self) -> Iterator[Session]:
        """A session for reading; its transaction is rolled back when it closes."""
        with self._read_sessions() as session:
            yield session

    @contextmanager
    def write(self) -> Iterator[Session]:
        """A session for one write transaction, committed on success, rolled back on error.

        Runs in the caller's thread. On SQLite it holds the writer lock for the whole
        transaction, so it never overlaps a batch of the writer thread.
        """
        with (
            self._write_lock or nullcontext(),
            self._write_sessions() as session,
            session.begin(),
        ):
            yield session

    # -- the writer -----------------------------------------------------------------------

    def run_write(self, fn: Callable[[Any], T], *, orm: bool = True) -> T:
        """Run ``fn(session)`` in a write transaction and return its result after the commit.

        If ``fn`` raises, nothing it did is kept and the exception propagates. ``fn`` runs in
        the writer thread, batched with other jobs (module docstring): it must not rely on
        thread-local state nor call :meth:`run_write` itself, and what it returns must stay
        valid after its session closes (plain values, or ORM objects whose attributes are
        loaded). ``orm=False``: ``fn`` gets a :class:`WriteConnection` (see
        :class:`WriteJob`).
        """
        if threading.current_thread() is self._writer:
            raise RuntimeError("run_write called from inside a write job: it would deadlock")
        job = WriteJob(fn, orm)
        job.event = threading.Event()
        self._submit(job)
        job.event.wait()
        if job.error is not None:
            raise job.error
        return job.value

    async def run_write_async(self, fn: Callable[[Any], T], *, orm: bool = True) -> T:
        """:meth:`run_write` for coroutines: awaits the commit without blocking the loop.

        On SQLite an ``orm=False`` job runs in the event loop's own thread (see
        :class:`_LoopWriter`); every other job goes to the writer thread.
        """
        loop = asyncio.get_running_loop()
        job = WriteJob(fn, orm)
        job.loop, job.future = loop, loop.create_future()
        if self.is_sqlite and not orm:
            inline = self._loop_writers.get(loop)
            if inline is None:
                # A loop writer per event loop (tests run several); the writer lock keeps
                # them, the writer thread and write() to one writer at a time.
                for old in [w for w in self._loop_writers.values() if w.loop.is_closed()]:
                    old.close()
                    del self._loop_writers[old.loop]
                inline = self._loop_writers[loop] = _LoopWriter(self, loop)
            inline.submit(job)
        else:
            self._submit(job)
        return await job.future

    def _submit(self, job: WriteJob) -> None:
        # Under the lock: the writer decides to exit under it too, so a job is never queued
        # for a writer that has already decided to stop.
        with self._writer_start:
            if self._writer is None:
                self._writer = threading.Thread(
                    target=self._write_loop, name=f"fapl-writer-{self.dialect}", daemon=True
                )
                self._writer.start()
            self._jobs.put(job)

    def _write_loop(self) -> None:
        jobs = self._jobs
        retry: list[WriteJob] = []
        stopping = False
        while True:
            batch, retry = retry, []
            if not batch:
                if stopping:
                    with self._writer_start:
                        if jobs.empty():
                            self._writer = None
                            return
                first = jobs.get()
                if first is _STOP:
                    stopping = True
                    continue
                batch.append(first)
            while len(batch) < MAX_GROUP_COMMIT:
                try:
                    job = jobs.get_nowait()
                except queue.Empty:
                    break
                if job is _STOP:
                    stopping = True
                    continue
                batch.append(job)
            try:
                self._run_batch(batch)
            except BaseException as exc:  # a bug here must not leave callers waiting
                for job in batch:
                    if job.error is None:
                        job.error, job.value = exc, None
            done = []
            for job in batch:
                if _retryable(job.error) and job.retries < MAX_RETRIES:
                    job.retries += 1
                    job.error = None
                    retry.append(job)
                else:
                    done.append(job)
            _settle(done)

    def _run_batch(self, batch: list[WriteJob]) -> None:
        """Run jobs in one transaction, each in a savepoint; one commit for all of them.

        On PostgreSQL a batch of ``orm=False`` jobs is first run without savepoints
        (:meth:`_run_batch_together`): each SAVEPOINT is a round trip, as costly as a
        statement of the job. Only if a job of it fails is the batch rolled back and run
        again here, each job in its savepoint, so a failure still undoes only its own job.
        """
        if self.is_postgresql and all(not job.orm for job in batch):
            if self._run_batch_together(batch):
                return
            for job in batch:
                job.value = job.error = None
        try:
            with (
                self._write_lock or nullcontext(),
                self._write_sessions() as session,
                session.begin(),
            ):
                raw = session.connection().connection.driver_connection  # BEGIN now
                if self.is_postgresql:
                    raw.execute(BATCH_LOCK_SQL)
                light = WriteConnection(self.engine.dialect, raw)
                savepoint = _JobSavepoint(raw, self.dialect)
                try:
                    for job in batch:
                        _run_job(session, light, savepoint, job)
                finally:
                    savepoint.close_cursor()
                    light.close()
        except BaseException as exc:  # the commit failed: no job in the batch is durable
            for job in batch:
                if job.error is None:
                    job.error, job.value = exc, None

    def _run_batch_together(self, batch: list[WriteJob]) -> bool:
        """Run ``orm=False`` jobs one after another in one transaction, with no savepoints,
        and commit. False if a job raised: the transaction was rolled back, nothing of the
        batch was kept, and it must be run again with each job in its savepoint (jobs are
        run again anyway when they lose a deadlock, so they must not mind). A batch of one
        job needs no second run: its error is its outcome."""
        try:
            with self._write_sessions() as session, session.begin():
                raw = session.connection().connection.driver_connection  # BEGIN now
                raw.execute(BATCH_LOCK_SQL)
                light = WriteConnection(self.engine.dialect, raw)
                try:
                    for job in batch:
                        try:
                            job.value = job.fn(light)
                        except Exception as exc:
                            job.error = exc
                            raise _RolledBack from None
                finally:
                    light.close()
        except _RolledBack:
            return len(batch) == 1
        except BaseException as exc:  # the commit failed: no job in the batch is durable
            for job in batch:
                if job.error is None:
                    job.error, job.value = exc, None
        return True

    def dispose(self) -> None:
        """Stop the writer (after the jobs queued so far) and close every pooled connection."""
        with self._writer_start:
            writer = self._writer
            if writer is not None:
                self._jobs.put(_STOP)
        if writer is not None:
            writer.join()
        for inline in self._loop_writers.values():
            inline.close()
        self._loop_writers.clear()
        self.engine.dispose()

    def __repr__(self) -> str:
        return f"Database({self.url.render_as_string(hide_password=True)!r})"


class _RolledBack(Exception):
    """A job of a batch run without savepoints failed: roll the whole batch back."""


class WriteConnection:
    """What an ``orm=False`` write job receives: the dialect and the DB-API connection of
    the writer's open transaction. Run :class:`Prepared` statements on it, nothing else:
    the transaction and its savepoints belong to the writer."""

    __slots__ = ("dialect", "driver_connection", "_cursors")

    def __init__(self, dialect: Dialect, driver_connection: Any) -> None:
        self.dialect = dialect
        self.driver_connection = driver_connection
        self._cursors: list[Any] = []

    def cursor(self, i: int = 0) -> Any:
        """The batch's ``i``-th DB-API cursor, reused by every statement of the batch (a new
        psycopg cursor per statement cost more than running some of them); statements sent
        together (:func:`rows_together`) need one each."""
        cursors = self._cursors
        while len(cursors) <= i:
            cursors.append(self.driver_connection.cursor())
        return cursors[i]

    def close(self) -> None:
        """Close the cursors (the writer calls this when the batch is done)."""
        cursors, self._cursors = self._cursors, []
        for cursor in cursors:
            with contextlib.suppress(Exception):
                cursor.close()


class _JobSavepoint:
    """The SAVEPOINT that ``orm=False`` jobs of a batch run in, one job after another.

    Between two such jobs the RELEASE of one and the SAVEPOINT of the next go to the server
    together (one round trip on PostgreSQL); a failed job is rolled back to it (the
    savepoint stays, for the next job); the COMMIT releases the last one. Before an ORM job
    it is released, so that a later rollback never reaches back into that job's work.
    """

    NAME = "fapl_job"

    def __init__(self, raw: Any, dialect: str) -> None:
        self._cursor = raw.cursor()
        self._combined = dialect == "postgresql"  # several statements in one execute()
        self._open = False

    def enter(self) -> None:
        if not self._open:
            self._cursor.execute(f"SAVEPOINT {self.NAME}")
            self._open = True
        elif self._combined:
            self._cursor.execute(f"RELEASE SAVEPOINT {self.NAME}; SAVEPOINT {self.NAME}")
        else:
            self._cursor.execute(f"RELEASE SAVEPOINT {self.NAME}")
            self._cursor.execute(f"SAVEPOINT {self.NAME}")

    def roll_back(self) -> None:
        self._cursor.execute(f"ROLLBACK TO SAVEPOINT {self.NAME}")

    def release(self) -> None:
        if self._open:
            self._cursor.execute(f"RELEASE SAVEPOINT {self.NAME}")
            self._open = False

    def close_cursor(self) -> None:
        with contextlib.suppress(Exception):
            self._cursor.close()


def _run_job(
    session: Session, light: WriteConnection, savepoint: _JobSavepoint, job: WriteJob
) -> None:
    if job.orm:
        savepoint.release()
        try:
            with session.begin_nested():
                job.value = job.fn(session)
        except Exception as exc:  # this job's error, handed back to its caller
            job.error = exc
        return
    _run_light_job(light, savepoint, job)


def _run_light_job(light: WriteConnection, savepoint: _JobSavepoint, job: WriteJob) -> None:
    """An ``orm=False`` job in the savepoint: a failure undoes only its own statements."""
    savepoint.enter()
    try:
        job.value = job.fn(light)
    except Exception as exc:  # this job's error, handed back to its caller
        job.error = exc
        savepoint.roll_back()


class _LoopWriter:
    """Group commit on SQLite for ``orm=False`` jobs of coroutines, in the loop's thread.

    Why: the statements of a job take microseconds, but in a writer *thread* each one
    releases the GIL inside SQLite and then waits for the event loop's thread to give it
    back, up to the interpreter's switch interval, so under load the writer spent most of
    its time waiting. Here the loop runs the jobs itself, between requests, and only the
    COMMIT (the fsync, a few ms, during which the GIL is free) goes to a thread.

    One batch at a time: it takes the database's writer lock (shared with the writer thread
    and :meth:`Database.write`, so there is still one writer), BEGIN IMMEDIATE, runs the
    jobs queued so far (each in a savepoint), and hands the COMMIT, the connection's return
    and the lock's release to the commit thread; the jobs' futures are resolved after the
    commit succeeded. Its connection never waits for SQLite's lock on the loop: BEGIN is
    tried with no busy timeout, and if another process holds the lock, the wait happens in
    the commit thread.
    """

    def __init__(self, db: Database, loop: asyncio.AbstractEventLoop) -> None:
        self.db = db
        self.loop = loop
        self.pending: list[WriteJob] = []
        self.task: asyncio.Task | None = None
        self.raw: Any = None  # a pooled connection kept for this writer, busy_timeout 0
        self.executor: concurrent.futures.ThreadPoolExecutor | None = None

    def submit(self, job: WriteJob) -> None:
        self.pending.append(job)
        if self.task is None:
            self.task = self.loop.create_task(self._drain())

    async def _drain(self) -> None:
        try:
            while self.pending:
                batch = self.pending[:MAX_GROUP_COMMIT]
                del self.pending[:MAX_GROUP_COMMIT]
                try:
                    await self._run_batch(batch)
                except BaseException as exc:  # cancelled, or a bug: never leave callers waiting
                    for job in batch:
                        if job.error is None:
                            job.error, job.value = exc, None
                    _resolve(batch)
                    raise
                _resolve(batch)
        finally:
            self.task = None

    def _connection(self) -> Any:
        if self.raw is None:
            raw = self.db.engine.raw_connection()
            raw.driver_connection.execute("PRAGMA busy_timeout=0")
            self.raw = raw
        return self.raw

    async def _run_batch(self, batch: list[WriteJob]) -> None:
        db, lock = self.db, self.db._write_lock
        assert lock is not None
        if not lock.acquire(blocking=False):  # the writer thread or a write() holds it
            acquiring = self.loop.run_in_executor(self._thread(), lock.acquire)
            try:
                await asyncio.shield(acquiring)
            except asyncio.CancelledError:
                acquiring.add_done_callback(lambda _f: lock.release())
                raise
        released = False
        try:
            conn = self._connection()
            raw = conn.driver_connection
            try:
                raw.execute("BEGIN IMMEDIATE")
            except sqlite3.OperationalError as exc:
                if exc.sqlite_errorcode != sqlite3.SQLITE_BUSY:
                    raise
                await self._off_loop(_begin_waiting, raw)  # another process is writing
            light = WriteConnection(db.engine.dialect, raw)
            savepoint = _JobSavepoint(raw, db.dialect)
            try:
                for job in batch:
                    _run_light_job(light, savepoint, job)
            finally:
                savepoint.close_cursor()
                light.close()
            # From here the commit thread owns the transaction and the lock.
            released = True
            await self._off_loop(_commit_and_release, raw, lock)
        except BaseException as exc:
            if not released:
                self._discard()
                lock.release()
            for job in batch:
                if job.error is None:
                    job.error, job.value = exc, None
            if isinstance(exc, sqlite3.Error | DBAPIError):
                self._discard()  # the next batch starts on a fresh connection
            elif not isinstance(exc, Exception):
                raise

    async def _off_loop(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Run ``fn`` in the commit thread; it finishes even if this coroutine is cancelled."""
        return await asyncio.shield(self.loop.run_in_executor(self._thread(), fn, *args))

    def _thread(self) -> concurrent.futures.ThreadPoolExecutor:
        """This writer's own thread for COMMITs and waits. Its own: with one shared by
        several loop writers, one's wait for the lock could queue ahead of the COMMIT that
        would release it."""
        if self.executor is None:
            self.executor = concurrent.futures.ThreadPoolExecutor(
                max_workers=1, thread_name_prefix="fapl-commit"
            )
        return self.executor

    def _discard(self) -> None:
        raw, self.raw = self.raw, None
        if raw is not None:
            with contextlib.suppress(Exception):
                raw.driver_connection.rollback()
            with contextlib.suppress(Exception):
                raw.invalidate()

    def close(self) -> None:
        """Finish the last COMMIT, return the connection to the pool (with the usual busy
        timeout)."""
        executor, self.executor = self.executor, None
        if executor is not None:
            executor.shutdown(wait=True)
        raw, self.raw = self.raw, None
        if raw is not None:
            with contextlib.suppress(Exception):
                raw.driver_connection.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
            raw.close()


def _begin_waiting(raw: Any) -> None:
    """BEGIN IMMEDIATE with the usual busy timeout (in the commit thread)."""
    raw.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
    try:
        raw.execute("BEGIN IMMEDIATE")
    finally:
        raw.execute("PRAGMA busy_timeout=0")


def _commit_and_release(raw: Any, lock: threading.Lock) -> None:
    """COMMIT (the fsync) in the commit thread, then give the writer lock back."""
    try:
        try:
            raw.execute("COMMIT")
        except BaseException:
            with contextlib.suppress(Exception):
                raw.execute("ROLLBACK")
            raise
    finally:
        lock.release()


def _retryable(error: BaseException | None) -> bool:
    if error is None:
        return False
    orig = getattr(error, "orig", error)
    return getattr(orig, "sqlstate", None) in RETRYABLE_SQLSTATES


def _settle(jobs: list[WriteJob]) -> None:
    """Hand each job its outcome: wake sync callers, resolve futures on their loops."""
    by_loop: dict[asyncio.AbstractEventLoop, list[WriteJob]] = {}
    for job in jobs:
        if job.event is not None:
            job.event.set()
        elif job.loop is not None:
            by_loop.setdefault(job.loop, []).append(job)
    for loop, waiting in by_loop.items():
        with contextlib.suppress(RuntimeError):  # a closed loop: nobody is waiting any more
            loop.call_soon_threadsafe(_resolve, waiting)


def _resolve(jobs: list[WriteJob]) -> None:
    for job in jobs:
        future = job.future
        if future is None or future.done():  # cancelled: the client went away
            continue
        if isinstance(job.error, asyncio.CancelledError):
            future.cancel()
        elif job.error is not None:
            future.set_exception(job.error)
        else:
            future.set_result(job.value)


# -- prepared statements on the DB-API connection -----------------------------------------

# What Prepared reads from SQLAlchemy beyond its documented API. SQLAlchemy is pinned to one
# minor version (pyproject.toml); check_sqlalchemy_internals() verifies every one of these
# for a dialect (the tests run it for SQLite and PostgreSQL, and Prepared before its first
# compile on each dialect), so an upgrade that changes one fails loudly, naming it.
SQLALCHEMY_INTERNALS = (
    "SQLCompiler.binds: dict of bind name -> BindParameter",
    "SQLCompiler.escaped_bind_names: mapping of bind names the dialect had to escape",
    "SQLCompiler.positional / SQLCompiler.positiontup: the bind names in positional order",
    "SQLCompiler.construct_params(values): the parameter dict of one execution",
    "BindParameter.expanding / .literal_execute / .required: bool flags",
    "Insert._returning: the RETURNING columns of an insert/update (non-empty when set)",
    "Insert.returning_column_descriptions: [{'name': ..., 'type': ...}]",
    "Dialect.loaded_dbapi: the DB-API module, with .Error",
    "DBAPIError.instance(statement, params, orig, dbapi_base_err, dialect=...)",
)
_CHECKED_DIALECTS: set[str] = set()


def check_sqlalchemy_internals(dialect: Dialect) -> None:
    """Check every attribute in :data:`SQLALCHEMY_INTERNALS` on ``dialect``'s compiler and
    statements; raise RuntimeError naming the first one that is missing or changed."""
    from sqlalchemy import Column, Integer, MetaData, Table, bindparam, insert, select
    from sqlalchemy.sql.elements import BindParameter

    def fail(attribute: str, got: Any) -> None:
        raise RuntimeError(
            f"SQLAlchemy {sqlalchemy_version} changed {attribute} (got {got!r}), which "
            "server.db.engine.Prepared relies on: adapt _Compiled or pin the SQLAlchemy "
            "version it was written for (pyproject.toml)"
        )

    table = Table("t", MetaData(), Column("id", Integer, primary_key=True), Column("x", Integer))
    query = select(table.c.id).where(table.c.x == bindparam("p_x", type_=Integer()))
    compiled = query.compile(dialect=dialect)
    binds = getattr(compiled, "binds", None)
    if not isinstance(binds, dict) or not isinstance(binds.get("p_x"), BindParameter):
        fail("SQLCompiler.binds", binds)
    for flag in ("expanding", "literal_execute", "required"):
        if not isinstance(getattr(binds["p_x"], flag, None), bool):
            fail(f"BindParameter.{flag}", getattr(binds["p_x"], flag, None))
    escaped = getattr(compiled, "escaped_bind_names", None)
    if escaped is None or not hasattr(escaped, "items"):
        fail("SQLCompiler.escaped_bind_names", escaped)
    positional = getattr(compiled, "positional", None)
    if not isinstance(positional, bool):
        fail("SQLCompiler.positional", positional)
    if positional and list(getattr(compiled, "positiontup", None) or ()) != ["p_x"]:
        fail("SQLCompiler.positiontup", getattr(compiled, "positiontup", None))
    construct = getattr(compiled, "construct_params", None)
    params = construct({"p_x": 3}) if callable(construct) else None
    if not isinstance(params, dict) or params.get("p_x") != 3:
        fail("SQLCompiler.construct_params", params)
    returning = insert(table).values(x=bindparam("p_x")).returning(table.c.id)
    if not getattr(returning, "_returning", None):
        fail("Insert._returning", getattr(returning, "_returning", None))
    described = getattr(returning, "returning_column_descriptions", None)
    if not described or not {"name", "type"} <= set(described[0]):
        fail("Insert.returning_column_descriptions", described)
    if not hasattr(type(dialect), "loaded_dbapi"):
        fail("Dialect.loaded_dbapi", None)
    # (A dialect made only to render SQL has no DB-API.)
    if dialect.dbapi is not None and not isinstance(
        getattr(dialect.loaded_dbapi, "Error", None), type
    ):
        fail("Dialect.loaded_dbapi", dialect.loaded_dbapi)
    if not callable(getattr(DBAPIError, "instance", None)):
        fail("DBAPIError.instance", getattr(DBAPIError, "instance", None))


class _Compiled:
    __slots__ = (
        "sql",
        "order",
        "defaults",
        "processors",
        "required",
        "types",
        "dialect",
        "columns",
        "row",
    )

    def __init__(self, statement: Any, dialect: Dialect) -> None:
        if dialect.name not in _CHECKED_DIALECTS:
            check_sqlalchemy_internals(dialect)
            _CHECKED_DIALECTS.add(dialect.name)
        compiled = statement.compile(dialect=dialect)
        for name, bind in compiled.binds.items():
            if bind.expanding or bind.literal_execute:
                raise ValueError(
                    f"bind parameter {name!r} is expanding (IN list): Prepared statements "
                    "need one fixed SQL string"
                )
        if compiled.escaped_bind_names:
            raise ValueError(f"bind names that need escaping: {dict(compiled.escaped_bind_names)}")
        self.sql = compiled.string
        self.order = tuple(compiled.positiontup) if compiled.positional else None
        binds = compiled.binds

        def processor(name: str):
            return binds[name].type.dialect_impl(dialect).bind_processor(dialect)

        self.required = frozenset(n for n, b in binds.items() if b.required)
        params = compiled.construct_params(dict.fromkeys(self.required))
        self.processors = {n: p for n in params if (p := processor(n)) is not None}
        self.defaults = {
            n: (self.processors[n](v) if n in self.processors else v)
            for n, v in params.items()
            if n not in self.required
        }
        if hasattr(statement, "selected_columns"):
            cols = [(c.key, c.type) for c in statement.selected_columns]
        elif getattr(statement, "_returning", None):
            cols = [(d["name"], d["type"]) for d in statement.returning_column_descriptions]
        else:
            cols = []
        self.types = tuple(t.dialect_impl(dialect) for _, t in cols)
        self.dialect = dialect
        self.columns: tuple | None = None  # result processors, from the first description
        self.row = collections.namedtuple("Row", [k for k, _ in cols], rename=True)

    def bind(self, params: Mapping[str, Any] | None) -> Any:
        """The DB-API parameters of one execution with ``params``."""
        values = dict(self.defaults)
        if params:
            procs = self.processors
            for name, value in params.items():
                proc = procs.get(name)
                values[name] = value if proc is None or value is None else proc(value)
        missing = self.required.difference(values)
        if missing:
            raise KeyError(f"missing bind parameter(s) {sorted(missing)} for: {self.sql}")
        return values if self.order is None else tuple(values[n] for n in self.order)

    def fetch(self, cursor: Any) -> list:
        """The rows of the statement just executed on ``cursor``, converted."""
        # psycopg builds cursor.description anew on every access; its result says whether
        # there are columns without that.
        result = getattr(cursor, "pgresult", None)
        if result is not None:
            fetched = cursor.fetchall() if result.nfields else []
        else:
            fetched = cursor.fetchall() if cursor.description is not None else []
        if not fetched:
            return []
        procs = self.columns
        if procs is None:  # the first rows: their types, once
            procs = self.result_processors(cursor.description)
        make = tuple if self.row is tuple else self.row._make
        if not any(procs):
            return [make(r) for r in fetched]
        return [
            make([v if p is None or v is None else p(v) for p, v in zip(procs, r, strict=True)])
            for r in fetched
        ]

    def result_processors(self, description: Any) -> tuple:
        """Per-column converters; some need the DB-API type code (PostgreSQL numerics)."""
        if self.columns is None:
            if not self.types:  # textual SQL without declared columns: values as they come
                self.row = tuple
                self.columns = (None,) * len(description)
                return self.columns
            if len(description) != len(self.types):
                raise RuntimeError(
                    f"{len(description)} result columns, expected "
                    f"{len(self.types)}, for: {self.sql}"
                )
            self.columns = tuple(
                t.result_processor(self.dialect, d[1])
                for t, d in zip(self.types, description, strict=True)
            )
        return self.columns


# Where a Prepared statement can run: a Session's or Connection's transaction, or a write
# job's WriteConnection.
Executor = Session | Connection | WriteConnection


class Prepared:
    """A Core statement compiled once per dialect and executed on the raw DB-API connection.

    The SQL, the bind and result type conversions are SQLAlchemy's own (compiled from the
    statement); only the per-execution machinery is skipped. Every bind parameter must be
    named (``bindparam("p_x")``) or a literal fixed at build time; no expanding IN lists.
    Execution happens inside the caller's transaction (the Session's or Connection's).
    DB-API errors are raised as SQLAlchemy's wrapped exceptions (IntegrityError, ...).
    """

    __slots__ = ("statement", "_compiled")

    def __init__(self, statement: Any) -> None:
        self.statement = statement
        self._compiled: dict[str, _Compiled] = {}

    def _for(self, dialect: Dialect) -> _Compiled:
        compiled = self._compiled.get(dialect.name)
        if compiled is None:
            compiled = self._compiled[dialect.name] = _Compiled(self.statement, dialect)
        return compiled

    def rows(self, conn: Executor, params: Mapping[str, Any] | None = None) -> list:
        """Execute and return every row (named tuples; [] for a statement without rows)."""
        if isinstance(conn, WriteConnection):
            dialect, cursor, own = conn.dialect, conn.cursor(), False
        else:
            connection = conn.connection() if isinstance(conn, Session) else conn
            dialect, own = connection.dialect, True
            cursor = connection.connection.driver_connection.cursor()
        c = self._for(dialect)
        bound = c.bind(params)
        try:
            cursor.execute(c.sql, bound)
            return c.fetch(cursor)
        except dialect.loaded_dbapi.Error as exc:
            raise DBAPIError.instance(
                c.sql, bound, exc, dialect.loaded_dbapi.Error, dialect=dialect
            ) from exc
        finally:
            if own:
                cursor.close()

    def first(self, conn: Executor, params: Mapping[str, Any] | None = None):
        """The first row, or None."""
        rows = self.rows(conn, params)
        return rows[0] if rows else None

    def scalar(self, conn: Executor, params: Mapping[str, Any] | None = None):
        """The first column of the first row, or None."""
        rows = self.rows(conn, params)
        return rows[0][0] if rows else None

    def sql(self, dialect: Dialect) -> str:
        """The SQL text run on ``dialect`` (for logs and tests)."""
        return self._for(dialect).sql


def rows_together(conn: Executor, *steps: tuple[Prepared, Mapping[str, Any]]) -> list:
    """Run ``(statement, params)`` steps one after another and return each one's rows.

    On PostgreSQL they go to the server in one round trip (psycopg's pipeline mode), and
    each is still a statement of its own: it starts after the one before it has finished
    (and, in READ COMMITTED, with a snapshot taken then). For steps whose parameters do not
    depend on an earlier step's rows. Elsewhere (SQLite, a Session's or Connection's
    transaction) the steps run one by one.
    """
    if not isinstance(conn, WriteConnection) or conn.dialect.name != "postgresql":
        return [statement.rows(conn, params) for statement, params in steps]
    dialect = conn.dialect
    raw = conn.driver_connection
    runs = []
    for i, (statement, params) in enumerate(steps):
        c = statement._for(dialect)
        runs.append((c, c.bind(params), conn.cursor(i)))
    try:
        with raw.pipeline():
            for c, bound, cursor in runs:
                cursor.execute(c.sql, bound)
        return [c.fetch(cursor) for c, _, cursor in runs]
    except dialect.loaded_dbapi.Error as exc:
        sql = "; ".join(c.sql for c, _, _ in runs)
        raise DBAPIError.instance(
            sql, [b for _, b, _ in runs], exc, dialect.loaded_dbapi.Error, dialect=dialect
        ) from exc


def _configure_sqlite(engine: Engine, synchronous: str) -> None:
    """Per-connection PRAGMAs and explicit transaction starts for pysqlite.

    pysqlite's own transaction handling starts transactions lazily and never as IMMEDIATE;
    we switch it to autocommit mode and emit BEGIN ourselves (the recipe in SQLAlchemy's
    SQLite dialect documentation). A write transaction that began DEFERRED would read a
    snapshot and could then fail to upgrade to a write lock; BEGIN IMMEDIATE takes the write
    lock up front.
    """

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection, _record) -> None:  # noqa: ANN001 - DB-API object
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        try:
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
            cursor.execute(f"PRAGMA synchronous={synchronous}")
        finally:
            cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn) -> None:  # noqa: ANN001 - sqlalchemy Connection
        if conn.get_execution_options().get("fapl_write"):
            conn.exec_driver_sql("BEGIN IMMEDIATE")
        else:
            conn.exec_driver_sql("BEGIN")
