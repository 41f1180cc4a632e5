"""The preference database: SQLAlchemy 2 typed models.

The schema is the contract between the trainer and the labelling service
(``/work/shared/DESIGN.md``, "Preference DB"). Migrations in :mod:`server.migrations` create
exactly these tables; a test compares the two on SQLite and PostgreSQL.

Conventions
-----------
- All timestamps are timezone-aware UTC datetimes in Python (:class:`UTCDateTime`).
- ``Judgement.preference`` is P(A ≻ B) with A = ``Query.segment_a_id`` and
  B = ``Query.segment_b_id`` (DB order): 1.0 for (1,0), 0.0 for (0,1), 0.5 for (0.5,0.5).
  ``display_order`` records what the rater saw on screen: "AB" (A on the left) or "BA".
- Judgement ids only grow (``AUTOINCREMENT`` on SQLite, a sequence on PostgreSQL) and are
  committed in id order (see :mod:`server.assignment`), so they serve as the trainer's
  polling cursor.
- Derived facts (how many judgements a query has, a rater's progress) are computed with
  ``COUNT`` when needed, never stored as counters. The one stored derived fact is
  ``Query.status == "closed"``: it is set in the same locked transaction that inserts the
  K-th judgement, so it cannot drift, and it keeps the assignment scan on an index.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.dialects.postgresql import JSONB
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.types import TypeDecorator

ROLES = ("rater", "operator", "admin")
"""Roles in increasing order of privilege: each role may do everything the previous may."""

RUN_STATUSES = ("queued", "running", "done", "failed", "cancelled")
SEGMENT_SOURCES = ("expert", "exploration", "temporary", "policy")
QUERY_STATUSES = ("open", "closed", "cancelled")
LEASE_STATES = ("leased", "released", "completed")
DISPLAY_ORDERS = ("AB", "BA")
PREFERENCES = (1.0, 0.5, 0.0)

# Stable constraint names on every backend, so migrations can refer to them.
NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    """The current time as an aware UTC datetime (the service's default clock)."""
    return datetime.now(UTC)


def _in(column: str, values: tuple) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


class UTCDateTime(TypeDecorator):
    """Aware UTC datetimes in Python; ``timestamptz`` on PostgreSQL, naive UTC text on SQLite.

    SQLite has no time zones, so values are normalised to UTC and stored naive; that keeps
    lexicographic comparisons (``expires_at > :now``) correct there.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"naive datetime {value!r}: expected an aware datetime (UTC)")
        value = value.astimezone(UTC)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


JSONType = JSON().with_variant(JSONB(), "postgresql")


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {datetime: UTCDateTime(), dict[str, Any]: JSONType}


class Rater(Base):
    """A person or program that labels pairs, or operates/administers the service.

    The bearer token is never stored: only its SHA-256 hex digest (:mod:`server.auth`).
    """

    __tablename__ = "raters"
    __table_args__ = (CheckConstraint(_in("role", ROLES), name="role"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    role: Mapped[str] = mapped_column(String(16))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    disabled: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Run(Base):
    """A training run, which is also a job in the queue a trainer worker pulls from.

    ``kind`` names the algorithm (e.g. "fapl", "apl"); ``config`` is its JSON configuration.
    Status moves queued → running → done | failed; queued or running → cancelled.

    A running job is leased: its worker renews ``lease_expires_at`` with each heartbeat
    (``heartbeat_at``, ``progress``). A job whose lease ran out (a dead worker) is claimed
    again by the next worker; ``attempt`` counts the claims and fences the old worker out:
    its heartbeats and status reports name a stale attempt and are refused.

    On PostgreSQL the job also waits in procrastinate's queue: ``queue_job_id`` is its
    procrastinate job (``server.job_queue``); NULL on SQLite, where this table is the queue.
    """

    __tablename__ = "runs"
    __table_args__ = (
        CheckConstraint(_in("status", RUN_STATUSES), name="status"),
        Index("ix_runs_status_id", "status", "id"),
        Index("ix_runs_status_lease", "status", "lease_expires_at"),
        Index("ix_runs_queue_job_id", "queue_job_id", unique=True),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(64))
    config: Mapped[dict[str, Any]] = mapped_column(default=dict)
    status: Mapped[str] = mapped_column(String(16), default="queued")
    created_by: Mapped[int | None] = mapped_column(ForeignKey("raters.id"))
    worker: Mapped[str | None] = mapped_column(String(200))
    message: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column()
    finished_at: Mapped[datetime | None] = mapped_column()
    attempt: Mapped[int] = mapped_column(Integer, default=0, server_default="0")
    heartbeat_at: Mapped[datetime | None] = mapped_column()
    lease_expires_at: Mapped[datetime | None] = mapped_column()
    progress: Mapped[float | None] = mapped_column(Float)
    queue_job_id: Mapped[int | None] = mapped_column(BigInteger)


class Segment(Base):
    """A trajectory segment stored in the MCAP segment store, known here by its store id.

    ``store_file`` is the MCAP file (relative to the store directory) holding it; ``stats``
    is the summary the store wrote in the segment's metadata record.
    """

    __tablename__ = "segments"
    __table_args__ = (
        CheckConstraint(_in("source", SEGMENT_SOURCES), name="source"),
        CheckConstraint("start_step >= 0", name="start_step"),
        CheckConstraint("length >= 1", name="length"),
        Index("ix_segments_run_id", "run_id"),
    )

    id: Mapped[str] = mapped_column(String(200), primary_key=True)
    run_id: Mapped[int | None] = mapped_column(ForeignKey("runs.id"))
    episode: Mapped[int] = mapped_column(Integer)
    source: Mapped[str] = mapped_column(String(16))
    start_step: Mapped[int] = mapped_column(Integer)
    length: Mapped[int] = mapped_column(Integer)
    stats: Mapped[dict[str, Any]] = mapped_column(default=dict)
    store_file: Mapped[str] = mapped_column(String(500))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class Query(Base):
    """A pair of segments (A, B) the trainer wants judged by ``required_judgements`` raters.

    ``priority`` (e.g. the reward ensemble's disagreement) orders assignment, highest first.
    Gold queries have a known answer ``gold_preference`` (P(A ≻ B)) used to score raters;
    raters are never told which queries are gold. ``key`` is an optional client-chosen
    unique name that makes bulk registration safe to retry.
    """

    __tablename__ = "queries"
    __table_args__ = (
        CheckConstraint(_in("status", QUERY_STATUSES), name="status"),
        CheckConstraint("segment_a_id <> segment_b_id", name="distinct_segments"),
        CheckConstraint("required_judgements >= 1", name="required_judgements"),
        CheckConstraint(
            "(gold_preference IS NULL) OR " + _in("gold_preference", PREFERENCES),
            name="gold_preference",
        ),
        CheckConstraint(
            "(is_gold AND gold_preference IS NOT NULL) OR (NOT is_gold AND gold_preference IS NULL)",
            name="gold_has_answer",
        ),
        Index("ix_queries_run_id", "run_id"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    segment_a_id: Mapped[str] = mapped_column(ForeignKey("segments.id"))
    segment_b_id: Mapped[str] = mapped_column(ForeignKey("segments.id"))
    priority: Mapped[float] = mapped_column(Float, default=0.0)
    required_judgements: Mapped[int] = mapped_column(Integer, default=1)
    status: Mapped[str] = mapped_column(String(16), default="open")
    is_gold: Mapped[bool] = mapped_column(Boolean, default=False)
    gold_preference: Mapped[float | None] = mapped_column(Float)
    run_id: Mapped[int | None] = mapped_column(ForeignKey("runs.id"))
    key: Mapped[str | None] = mapped_column(String(200), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


# The assignment scan walks open queries of one kind (gold or not) in exactly the order it
# wants them (priority DESC, id ASC) and stops at the first eligible one; an ascending
# priority column would make SQLite sort every tie (and evaluate its subqueries) first.
Index("ix_queries_assign", Query.status, Query.is_gold, Query.priority.desc(), Query.id)


class Assignment(Base):
    """A rater's lease on a query: one row per (query, rater), renewed if it lapses.

    state "leased" counts toward the query's K while ``expires_at`` is in the future;
    "released" means the rater skipped it (they are not offered it again); "completed" means
    they judged it.
    """

    __tablename__ = "assignments"
    __table_args__ = (
        UniqueConstraint("query_id", "rater_id"),
        CheckConstraint(_in("state", LEASE_STATES), name="state"),
        CheckConstraint(_in("display_order", DISPLAY_ORDERS), name="display_order"),
        Index("ix_assignments_query_state", "query_id", "state", "expires_at"),
        Index("ix_assignments_rater_state", "rater_id", "state", "expires_at"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    query_id: Mapped[int] = mapped_column(ForeignKey("queries.id"))
    rater_id: Mapped[int] = mapped_column(ForeignKey("raters.id"))
    display_order: Mapped[str] = mapped_column(String(2))
    state: Mapped[str] = mapped_column(String(16), default="leased")
    leased_at: Mapped[datetime] = mapped_column()
    expires_at: Mapped[datetime] = mapped_column()
    ended_at: Mapped[datetime | None] = mapped_column()


class Judgement(Base):
    """One rater's answer to one query, stored once (UNIQUE(query, rater)).

    ``preference`` = P(A ≻ B) in DB order; ``display_order`` what the rater saw;
    ``time_to_decide_ms`` the client-measured time from showing the pair to the answer.
    """

    __tablename__ = "judgements"
    __table_args__ = (
        UniqueConstraint("query_id", "rater_id"),
        CheckConstraint(_in("preference", PREFERENCES), name="preference"),
        CheckConstraint(_in("display_order", DISPLAY_ORDERS), name="display_order"),
        CheckConstraint("time_to_decide_ms >= 0", name="time_to_decide_ms"),
        Index("ix_judgements_rater_id", "rater_id"),
        # AUTOINCREMENT: ids are never reused, even after a delete, so the cursor only grows.
        {"sqlite_autoincrement": True},
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    query_id: Mapped[int] = mapped_column(ForeignKey("queries.id"))
    rater_id: Mapped[int] = mapped_column(ForeignKey("raters.id"))
    preference: Mapped[float] = mapped_column(Float)
    display_order: Mapped[str] = mapped_column(String(2))
    time_to_decide_ms: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class RunMetric(Base):
    """One point of a run's learning curve, reported by its trainer worker: the value of
    ``name`` (e.g. ``success_rate``, ``labels_used``) at training ``step``. Ids are the
    readers' cursor, as for judgements."""

    __tablename__ = "run_metrics"
    __table_args__ = (Index("ix_run_metrics_run_id_id", "run_id", "id"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id"))
    step: Mapped[int] = mapped_column(Integer)
    name: Mapped[str] = mapped_column(String(64))
    value: Mapped[float] = mapped_column(Float)
    at: Mapped[datetime] = mapped_column(default=utcnow)


class AuditLog(Base):
    """Who did what to which object, for every state-changing administrative action.

    ``actor_id`` is NULL for actions taken on the command line (``details["via"] == "cli"``).
    """

    __tablename__ = "audit_log"
    __table_args__ = (Index("ix_audit_log_at", "at"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    actor_id: Mapped[int | None] = mapped_column(ForeignKey("raters.id"))
    action: Mapped[str] = mapped_column(String(64))
    target: Mapped[str] = mapped_column(String(200))
    details: Mapped[dict[str, Any]] = mapped_column(default=dict)
    at: Mapped[datetime] = mapped_column(default=utcnow)


__all__ = [
    "DISPLAY_ORDERS",
    "LEASE_STATES",
    "PREFERENCES",
    "QUERY_STATUSES",
    "ROLES",
    "RUN_STATUSES",
    "SEGMENT_SOURCES",
    "Assignment",
    "AuditLog",
    "Base",
    "Judgement",
    "Query",
    "Rater",
    "RunMetric",
    "Run",
    "Segment",
    "UTCDateTime",
    "utcnow",
]
