"""Where a job waits for a worker: the ``runs`` table itself (SQLite) or procrastinate's
queue in the same PostgreSQL database.

:mod:`server.jobs` (create, claim, heartbeat, report, cancel) is the one job interface; it
asks :func:`queue_for` which queue backs the session's database and calls it inside the
same transaction that changes the run, so the queue and the ``runs`` table (the record
operators see) commit or roll back together.

- **SQLite** (the embedded default, one machine): :class:`RunsTableQueue`. The ``runs`` row
  is the queue entry; a claim selects it.
- **PostgreSQL** (deployments, many workers): :class:`ProcrastinateQueue`. Every job is also
  a procrastinate job (task ``fapl.run_job``, queue = the job's kind, args ``{"run_id": …}``,
  ``lock`` and ``queueing_lock`` ``run:<id>``), deferred in the transaction that creates the
  run; ``runs.queue_job_id`` names it. A claim fetches through procrastinate's own
  ``fetch_job`` query (its ``procrastinate_fetch_job_v2`` function, ``FOR UPDATE SKIP
  LOCKED``), so two workers never get the same job. Procrastinate's job and the run move
  together::

      run       queued  running  done       failed  cancelled
      job       todo    doing    succeeded  failed  cancelled (was todo) | aborted (was doing)

  A takeover (a running run whose lease ran out) goes back through procrastinate: its job
  is retried (``retry_job``: doing → todo, ``attempts`` + 1, event ``deferred_for_retry``)
  with :data:`TAKEOVER_PRIORITY` and fetched again in the same transaction, so it is never
  left waiting while its run says running, and a dead worker's job resumes before a queued
  one starts. The per-run ``lock`` makes "one attempt at a time" a constraint of
  procrastinate's table: at most one ``doing`` job per run.

Workers never see procrastinate: they are clients of the service's HTTP API (``POST
/jobs/claim``, heartbeats, status reports), unchanged on the wire; procrastinate's worker
is not used (its ``worker_id`` stays NULL; the lease in ``runs`` is how a dead worker is
found). Procrastinate runs through its sync API on the service's own psycopg connection
(procrastinate's ``connection=`` argument, "atomic deferral within a user-managed
transaction"), never through a pool of its own.
"""

from __future__ import annotations

import contextlib
import functools
import logging
from collections.abc import Iterator
from datetime import datetime
from typing import Any, Protocol

from sqlalchemy import ColumnElement, select
from sqlalchemy.orm import Session

from server.db.models import Run

log = logging.getLogger(__name__)

#: The procrastinate task every fapl job is (workers run it through the HTTP API).
TASK_NAME = "fapl.run_job"
#: Procrastinate priority of a job taken over: fetched before any queued job (priority 0).
TAKEOVER_PRIORITY = 1
#: The newest procrastinate schema migration that migration 0004 applies (its schema.sql).
PROCRASTINATE_SCHEMA_MIGRATION = "03.04.00_50_post_add_retry_failed_job_procedure.sql"
# What a finished run's procrastinate job ends as (procrastinate_finish_job_v1's statuses).
_FINISH_STATUS = {"done": "succeeded", "failed": "failed", "cancelled": "aborted"}


def expired_lease(now: datetime) -> ColumnElement[bool]:
    """A running job whose worker stopped renewing its lease (or never had one)."""
    return (Run.status == "running") & (
        Run.lease_expires_at.is_(None) | (Run.lease_expires_at < now)
    )


def _oldest_expired(session: Session, kind: str | None, now: datetime) -> Run | None:
    stmt = (
        select(Run)
        .where(expired_lease(now))
        .order_by(Run.id)
        .limit(1)
        .with_for_update(skip_locked=True)
    )
    if kind is not None:
        stmt = stmt.where(Run.kind == kind)
    return session.execute(stmt).scalar_one_or_none()


class JobQueue(Protocol):
    """What :mod:`server.jobs` asks of a queue, inside the transaction changing the run."""

    def enqueue(self, session: Session, run: Run) -> None:
        """``run`` (queued, flushed) waits for a worker."""

    def next_job(self, session: Session, *, kind: str | None, now: datetime) -> Run | None:
        """The run a claim gets, locked: a running one whose lease ran out (a takeover,
        oldest first), else the oldest queued one; None if there is none."""

    def started_outside(self, session: Session, run: Run) -> None:
        """``run`` (queued) was reported running without a claim: it leaves the queue."""

    def finish(self, session: Session, run: Run, status: str) -> None:
        """``run`` (queued or running) becomes ``status``: done, failed or cancelled."""


class RunsTableQueue:
    """SQLite: the ``runs`` table is the queue (one machine; SQLite has one writer)."""

    def enqueue(self, session: Session, run: Run) -> None:
        pass

    def next_job(self, session: Session, *, kind: str | None, now: datetime) -> Run | None:
        run = _oldest_expired(session, kind, now)
        if run is not None:
            return run
        stmt = select(Run).where(Run.status == "queued").order_by(Run.id).limit(1)
        if kind is not None:
            stmt = stmt.where(Run.kind == kind)
        return session.execute(stmt.with_for_update(skip_locked=True)).scalar_one_or_none()

    def started_outside(self, session: Session, run: Run) -> None:
        pass

    def finish(self, session: Session, run: Run, status: str) -> None:
        pass


@functools.cache
def _procrastinate() -> Any:
    """Procrastinate's app over a sync psycopg connector that is never opened: every call
    passes the service's connection (so it joins the service's transaction)."""
    import procrastinate

    return procrastinate.App(connector=procrastinate.SyncPsycopgConnector())


@contextlib.contextmanager
def _database_errors() -> Iterator[None]:
    """Procrastinate wraps psycopg's errors in its own; hand on psycopg's, which the writer
    knows how to retry (deadlocks) and the API answers as 503 (the database is down)."""
    from procrastinate import exceptions

    try:
        yield
    except exceptions.ConnectorException as exc:
        cause = exc.__cause__
        import psycopg

        if isinstance(cause, psycopg.Error):
            raise cause from None
        raise


def _connection(session: Session) -> Any:
    """The psycopg connection of the session's transaction."""
    return session.connection().connection.driver_connection


def _lock(run_id: int) -> str:
    return f"run:{run_id}"


class ProcrastinateQueue:
    """PostgreSQL: procrastinate's queue in the service's database (module docstring)."""

    def _query_one(self, session: Session, query: str, **args: Any) -> dict[str, Any]:
        from procrastinate import sql

        app = _procrastinate()
        with _database_errors():
            return app.connector.execute_query_one_with_connection(
                _connection(session), query=sql.queries[query], **args
            )

    def _defer(self, session: Session, run: Run, priority: int = 0) -> int:
        app = _procrastinate()
        deferrer = app.configure_task(
            TASK_NAME,
            queue=run.kind,
            lock=_lock(run.id),
            queueing_lock=_lock(run.id),
            priority=priority,
            connection=_connection(session),
        )
        with _database_errors():
            job_id = deferrer.defer(run_id=run.id)
        run.queue_job_id = job_id
        return job_id

    def _status(self, session: Session, job_id: int) -> str | None:
        from procrastinate import exceptions

        app = _procrastinate()
        try:
            with _database_errors():
                status = app.job_manager.get_job_status(job_id, connection=_connection(session))
        except exceptions.NoResult:
            return None
        return status.value

    def _fetch(self, session: Session, kind: str | None) -> int | None:
        row = self._query_one(
            session, "fetch_job", queues=None if kind is None else [kind], worker_id=None
        )
        return row["id"]

    def enqueue(self, session: Session, run: Run) -> None:
        self._defer(session, run)

    def next_job(self, session: Session, *, kind: str | None, now: datetime) -> Run | None:
        run = _oldest_expired(session, kind, now)
        if run is not None:
            self._take_over(session, run)
            return run
        for _ in range(100):
            job_id = self._fetch(session, kind)
            if job_id is None:
                return None
            stmt = select(Run).where(Run.queue_job_id == job_id).with_for_update()
            run = session.execute(stmt).scalar_one_or_none()
            if run is not None and run.status == "queued":
                return run
            self._repair(session, job_id, run)
        return None

    def _take_over(self, session: Session, run: Run) -> None:
        """Send the expired run's job back through procrastinate and fetch it again."""
        status = None if run.queue_job_id is None else self._status(session, run.queue_job_id)
        if status == "doing":
            self._query_one(
                session,
                "retry_job",
                job_id=run.queue_job_id,
                retry_at=None,
                new_priority=TAKEOVER_PRIORITY,
                new_queue_name=None,
                new_lock=None,
            )
        elif status != "todo":  # never queued (reported running without a claim): defer it
            self._defer(session, run, priority=TAKEOVER_PRIORITY)
        fetched = self._fetch(session, run.kind)
        if fetched != run.queue_job_id:
            raise RuntimeError(
                f"job {run.id}: taking it over, procrastinate fetched job {fetched} instead of "
                f"its own {run.queue_job_id}: is a job of queue {run.kind!r} deferred with a "
                f"priority of {TAKEOVER_PRIORITY} or more outside fapl?"
            )

    def _repair(self, session: Session, job_id: int, run: Run | None) -> None:
        """A fetched procrastinate job whose run is not queued: end it as its run ended.

        Cannot happen through :mod:`server.jobs` (both change in one transaction); a job
        deferred or a run changed by hand would otherwise block every later claim."""
        status = "failed" if run is None else _FINISH_STATUS.get(run.status, "failed")
        log.warning(
            "procrastinate job %s is for %s: finishing it as %s",
            job_id,
            "no run" if run is None else f"run {run.id}, which is {run.status}",
            status,
        )
        self._query_one(session, "finish_job", job_id=job_id, status=status, delete_job=False)

    def started_outside(self, session: Session, run: Run) -> None:
        if run.queue_job_id is not None:
            app = _procrastinate()
            with _database_errors():
                app.job_manager.cancel_job_by_id(
                    run.queue_job_id, delete_job=True, connection=_connection(session)
                )
            run.queue_job_id = None

    def finish(self, session: Session, run: Run, status: str) -> None:
        if run.queue_job_id is None:
            return
        current = self._status(session, run.queue_job_id)
        if current == "todo" and status == "cancelled":
            app = _procrastinate()
            with _database_errors():
                app.job_manager.cancel_job_by_id(run.queue_job_id, connection=_connection(session))
        elif current in ("todo", "doing"):
            self._query_one(
                session,
                "finish_job",
                job_id=run.queue_job_id,
                status=_FINISH_STATUS[status],
                delete_job=False,
            )


_RUNS_TABLE = RunsTableQueue()
_PROCRASTINATE = ProcrastinateQueue()


def queue_for(session: Session) -> JobQueue:
    """The queue of the session's database: procrastinate on PostgreSQL, else the runs table."""
    if session.connection().dialect.name == "postgresql":
        return _PROCRASTINATE
    return _RUNS_TABLE


__all__ = [
    "JobQueue",
    "ProcrastinateQueue",
    "RunsTableQueue",
    "expired_lease",
    "queue_for",
]
