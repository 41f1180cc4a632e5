"""The training job queue: operators create and cancel jobs, trainer workers claim them.

A job *is* a run (table ``runs``): its id is the run id that the trainer's segments and
queries refer to. Status moves::

    queued ──claim──▶ running ──▶ done | failed
       └──────cancel──────┴──▶ cancelled      (its open queries are cancelled too)

Leases: a claim leases the job to its worker for ``lease_s`` seconds; the worker renews the
lease with :func:`heartbeat` (which also carries its progress and tells it when an operator
cancelled the job, so it can checkpoint and stop). A worker that dies stops renewing; once
its lease has run out the next :func:`claim_job` takes the job over (``running`` again,
``attempt`` + 1) and the new worker resumes from the run's checkpoint. ``attempt`` is the
fencing token: a heartbeat or status report naming another attempt is refused (409), so a
worker that was only slow, not dead, learns it lost the job and never writes over the new
one's work.

Where a job waits is :mod:`server.job_queue`'s: the ``runs`` table on SQLite, procrastinate's
queue on PostgreSQL (changed in the same transaction as the run, so the two never disagree).
A claim takes over a job whose lease ran out before it starts a queued one.
"""

from __future__ import annotations

from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from server.auth import audit
from server.db.models import RUN_STATUSES, Query, Run
from server.errors import Conflict, InvalidInput, NotFound
from server.job_queue import queue_for
from server.json_fields import check_json_object
from server.leases import LEASE_RANGE_S

FINAL = ("done", "failed", "cancelled")
#: Seconds a claim or heartbeat leases a job for, unless the worker asks otherwise.
DEFAULT_LEASE_S = 60.0
# Transitions a worker may report with update_status().
WORKER_TRANSITIONS = {"queued": ("running",), "running": ("running", "done", "failed")}


def create_job(
    session: Session, kind: str, config: dict[str, Any], *, actor_id: int, now: datetime
) -> Run:
    """Queue a job of ``kind`` (e.g. "fapl") with a JSON ``config``."""
    kind = kind.strip()
    if not kind:
        raise InvalidInput("job kind is empty: expected a name such as 'fapl'")
    check_json_object(config, "config")
    run = Run(kind=kind, config=config, status="queued", created_by=actor_id, created_at=now)
    session.add(run)
    session.flush()
    queue_for(session).enqueue(session, run)
    audit(session, actor_id, "job.create", f"run:{run.id}", {"kind": kind}, now)
    return run


def list_jobs(session: Session, status: str | None = None, limit: int = 100) -> list[Run]:
    """Jobs, newest first, optionally of one status."""
    if status is not None and status not in RUN_STATUSES:
        raise InvalidInput(f"status {status!r}: expected one of {', '.join(RUN_STATUSES)}")
    stmt = select(Run).order_by(Run.id.desc()).limit(limit)
    if status is not None:
        stmt = stmt.where(Run.status == status)
    return list(session.scalars(stmt))


def get_job(session: Session, run_id: int, *, lock: bool = False) -> Run:
    stmt = select(Run).where(Run.id == run_id)
    if lock:
        stmt = stmt.with_for_update()
    run = session.execute(stmt).scalar_one_or_none()
    if run is None:
        raise NotFound(f"job {run_id} does not exist")
    return run


def cancel_job(session: Session, run_id: int, *, actor_id: int, now: datetime) -> Run:
    """Cancel a queued or running job and withdraw its open queries. Idempotent."""
    run = get_job(session, run_id, lock=True)
    if run.status == "cancelled":
        return run
    if run.status in FINAL:
        raise Conflict(
            f"job {run_id} is {run.status}; only queued or running jobs can be cancelled"
        )
    queue_for(session).finish(session, run, "cancelled")
    run.status, run.finished_at, run.lease_expires_at = "cancelled", now, None
    withdrawn = session.execute(
        update(Query)
        .where(Query.run_id == run_id, Query.status == "open")
        .values(status="cancelled")
    ).rowcount
    audit(session, actor_id, "job.cancel", f"run:{run_id}", {"queries_cancelled": withdrawn}, now)
    return run


def _lease(lease_s: float) -> timedelta:
    low, high = LEASE_RANGE_S
    if not low <= lease_s <= high:
        raise InvalidInput(f"lease_s {lease_s}: expected {low:g} to {high:g} seconds")
    return timedelta(seconds=lease_s)


def claim_job(
    session: Session,
    worker: str,
    *,
    actor_id: int,
    now: datetime,
    kind: str | None = None,
    lease_s: float = DEFAULT_LEASE_S,
) -> Run | None:
    """Lease the next claimable job (of ``kind``, if given) to ``worker``; None if none.

    Claimable: running with a lease that ran out (its worker stopped sending heartbeats) --
    a takeover, oldest first, audited as such, with ``attempt`` + 1 -- else the oldest
    queued job (:mod:`server.job_queue` picks it). On PostgreSQL ``FOR UPDATE SKIP LOCKED``
    (the runs table's, and procrastinate's fetch) lets several workers claim at once
    without ever getting the same job.
    """
    worker = worker.strip()
    if not worker:
        raise InvalidInput("worker name is empty: expected e.g. the host and process id")
    lease = _lease(lease_s)
    run = queue_for(session).next_job(session, kind=kind, now=now)
    if run is None:
        return None
    previous = run.worker if run.status == "running" else None
    run.status, run.worker = "running", worker
    run.started_at = run.started_at or now
    run.attempt += 1
    run.heartbeat_at, run.lease_expires_at = now, now + lease
    details: dict[str, Any] = {"worker": worker, "attempt": run.attempt}
    if previous is not None:
        details["took_over_from"] = previous
    action = "job.takeover" if previous is not None else "job.claim"
    audit(session, actor_id, action, f"run:{run.id}", details, now)
    return run


def _check_lease(run: Run, worker: str, attempt: int) -> None:
    """Refuse a worker that no longer holds the job (fencing, module docstring)."""
    if run.attempt != attempt or run.worker != worker.strip():
        raise Conflict(
            f"job {run.id}: attempt {attempt} of worker {worker!r} no longer holds it "
            f"(attempt {run.attempt} of worker {run.worker!r} does): stop without writing"
        )


def heartbeat(
    session: Session,
    run_id: int,
    *,
    worker: str,
    attempt: int,
    progress: float | None,
    message: str | None,
    now: datetime,
    lease_s: float = DEFAULT_LEASE_S,
) -> Run:
    """Renew ``worker``'s lease on a running job and record its progress (0..1) and message.

    A cancelled job answers with its status (the worker should checkpoint and stop); a
    finished one, or one that another attempt holds, is a ``Conflict``.
    """
    lease = _lease(lease_s)
    if progress is not None and not 0.0 <= progress <= 1.0:
        raise InvalidInput(f"progress {progress}: expected a fraction from 0 to 1")
    run = get_job(session, run_id, lock=True)
    _check_lease(run, worker, attempt)
    if run.status == "cancelled":
        return run
    if run.status != "running":
        raise Conflict(f"job {run_id} is {run.status}: there is no lease to renew")
    run.heartbeat_at, run.lease_expires_at = now, now + lease
    if progress is not None:
        run.progress = progress
    if message is not None:
        run.message = message
    return run


def update_status(
    session: Session,
    run_id: int,
    status: str,
    *,
    message: str | None,
    actor_id: int,
    now: datetime,
    worker: str | None = None,
    attempt: int | None = None,
) -> Run:
    """A worker reports progress: running (again, with a message) or done / failed.

    A worker that holds a lease names it (``worker``, ``attempt``): a report from an attempt
    that lost the job is refused (fencing, module docstring).
    """
    run = get_job(session, run_id, lock=True)
    if attempt is not None:
        _check_lease(run, worker or "", attempt)
    allowed = WORKER_TRANSITIONS.get(run.status, ())
    if status not in allowed:
        raise Conflict(
            f"run {run_id} is {run.status}; it cannot become {status!r} "
            f"(allowed: {', '.join(allowed) or 'none, it is finished'})"
        )
    if run.status == "queued":
        run.started_at = now
        queue_for(session).started_outside(session, run)
    if status in FINAL:
        queue_for(session).finish(session, run, status)
    run.status = status
    if message is not None:
        run.message = message
    if status in FINAL:
        run.finished_at, run.lease_expires_at = now, None
        if status == "done":
            run.progress = 1.0
    audit(session, actor_id, "run.status", f"run:{run_id}", {"status": status}, now)
    return run
