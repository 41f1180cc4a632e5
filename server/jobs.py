"""The training job queue: operators create and cancel jobs, trainer workers claim them.

A job *is* a run (table ``runs``): its id is the run id that the trainer's segments and
queries refer to. Status moves::

    queued ──claim──▶ running ──▶ done | failed
       └──────cancel──────┴──▶ cancelled      (its open queries are cancelled too)
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from server.auth import audit
from server.db.models import RUN_STATUSES, Query, Run
from server.errors import Conflict, InvalidInput, NotFound
from server.json_fields import check_json_object

FINAL = ("done", "failed", "cancelled")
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
    run.status, run.finished_at = "cancelled", now
    withdrawn = session.execute(
        update(Query)
        .where(Query.run_id == run_id, Query.status == "open")
        .values(status="cancelled")
    ).rowcount
    audit(session, actor_id, "job.cancel", f"run:{run_id}", {"queries_cancelled": withdrawn}, now)
    return run


def claim_job(
    session: Session, worker: str, *, actor_id: int, now: datetime, kind: str | None = None
) -> Run | None:
    """Hand the oldest queued job (of ``kind``, if given) to ``worker``; None if none.

    On PostgreSQL ``FOR UPDATE SKIP LOCKED`` lets several workers claim at once without
    ever getting the same job.
    """
    worker = worker.strip()
    if not worker:
        raise InvalidInput("worker name is empty: expected e.g. the host and process id")
    stmt = (
        select(Run)
        .where(Run.status == "queued")
        .order_by(Run.id)
        .limit(1)
        .with_for_update(skip_locked=True)
    )
    if kind is not None:
        stmt = stmt.where(Run.kind == kind)
    run = session.execute(stmt).scalar_one_or_none()
    if run is None:
        return None
    run.status, run.worker, run.started_at = "running", worker, now
    audit(session, actor_id, "job.claim", f"run:{run.id}", {"worker": worker}, now)
    return run


def update_status(
    session: Session,
    run_id: int,
    status: str,
    *,
    message: str | None,
    actor_id: int,
    now: datetime,
) -> Run:
    """A worker reports progress: running (again, with a message) or done / failed."""
    run = get_job(session, run_id, lock=True)
    allowed = WORKER_TRANSITIONS.get(run.status, ())
    if status not in allowed:
        raise Conflict(
            f"run {run_id} is {run.status}; it cannot become {status!r} "
            f"(allowed: {', '.join(allowed) or 'none, it is finished'})"
        )
    if run.status == "queued":
        run.started_at = now
    run.status = status
    if message is not None:
        run.message = message
    if status in FINAL:
        run.finished_at = now
    audit(session, actor_id, "run.status", f"run:{run_id}", {"status": status}, now)
    return run
