"""What the trainer registers and reads: segments, queries, query and run status (the
judgement cursor is :mod:`server.judgements`).

Bulk registrations are all-or-nothing (one transaction) and safe to retry: a segment that is
already registered with identical metadata, or a query whose ``key`` is already registered
for the same pair, is reported as existing instead of duplicated; a *different* registration
under the same id or key is a conflict naming it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from server.auth import audit
from server.db.models import PREFERENCES, SEGMENT_SOURCES, Judgement, Query, Run, Segment
from server.errors import Conflict, InvalidInput, NotFound
from server.json_fields import check_json_object


@dataclass(frozen=True)
class SegmentSpec:
    """One segment to register: its store id and the metadata the store holds for it."""

    id: str
    episode: int
    source: str
    start_step: int
    length: int
    store_file: str
    run_id: int | None = None
    stats: dict[str, Any] | None = None


@dataclass(frozen=True)
class QuerySpec:
    """One pair to register. ``required_judgements`` None: the service default K."""

    segment_a: str
    segment_b: str
    priority: float = 0.0
    required_judgements: int | None = None
    is_gold: bool = False
    gold_preference: float | None = None
    run_id: int | None = None
    key: str | None = None


def _check_runs(session: Session, run_ids: set[int], what: str) -> None:
    if not run_ids:
        return
    found = set(session.scalars(select(Run.id).where(Run.id.in_(run_ids))))
    missing = sorted(run_ids - found)
    if missing:
        raise InvalidInput(f"{what} refer to run(s) {missing} that do not exist")


def register_segments(
    session: Session, specs: Sequence[SegmentSpec], *, actor_id: int, now: datetime
) -> tuple[int, int]:
    """Register segments; returns (newly registered, already registered identically)."""
    seen: dict[str, SegmentSpec] = {}
    for i, spec in enumerate(specs):
        if spec.source not in SEGMENT_SOURCES:
            raise InvalidInput(
                f"segments[{i}].source {spec.source!r}: expected one of {', '.join(SEGMENT_SOURCES)}"
            )
        if spec.stats is not None:
            check_json_object(spec.stats, f"segments[{i}].stats")
        if spec.id in seen and seen[spec.id] != spec:
            raise InvalidInput(f"segments[{i}]: id {spec.id!r} appears twice with different data")
        seen[spec.id] = spec
    _check_runs(session, {s.run_id for s in seen.values() if s.run_id is not None}, "segments")
    existing = {s.id: s for s in session.scalars(select(Segment).where(Segment.id.in_(list(seen))))}
    created = 0
    for spec in seen.values():
        old = existing.get(spec.id)
        if old is not None:
            same = (
                old.run_id == spec.run_id
                and old.episode == spec.episode
                and old.source == spec.source
                and old.start_step == spec.start_step
                and old.length == spec.length
                and old.store_file == spec.store_file
                and (old.stats or {}) == (spec.stats or {})
            )
            if not same:
                raise Conflict(f"segment {spec.id!r} is already registered with different metadata")
            continue
        session.add(
            Segment(
                id=spec.id,
                run_id=spec.run_id,
                episode=spec.episode,
                source=spec.source,
                start_step=spec.start_step,
                length=spec.length,
                stats=spec.stats or {},
                store_file=spec.store_file,
                created_at=now,
            )
        )
        created += 1
    if created:
        audit(session, actor_id, "segments.register", "segments", {"count": created}, now)
    session.flush()
    return created, len(seen) - created


def register_queries(
    session: Session,
    specs: Sequence[QuerySpec],
    *,
    default_required: int,
    actor_id: int,
    now: datetime,
) -> list[tuple[int, bool]]:
    """Register pairs; returns (query id, created) per spec, in order."""
    segment_ids = {s.segment_a for s in specs} | {s.segment_b for s in specs}
    found = set(session.scalars(select(Segment.id).where(Segment.id.in_(list(segment_ids)))))
    keys: dict[str, int] = {}
    for i, spec in enumerate(specs):
        for side in ("segment_a", "segment_b"):
            if getattr(spec, side) not in found:
                raise InvalidInput(
                    f"queries[{i}].{side}: segment {getattr(spec, side)!r} is not registered "
                    "(POST /api/v1/segments first)"
                )
        if spec.segment_a == spec.segment_b:
            raise InvalidInput(f"queries[{i}]: segment_a and segment_b are both {spec.segment_a!r}")
        if spec.required_judgements is not None and spec.required_judgements < 1:
            raise InvalidInput(
                f"queries[{i}].required_judgements {spec.required_judgements!r}: expected >= 1"
            )
        if spec.is_gold != (spec.gold_preference is not None):
            raise InvalidInput(
                f"queries[{i}]: a gold query needs gold_preference and only a gold query may "
                f"have one (is_gold={spec.is_gold}, gold_preference={spec.gold_preference})"
            )
        if spec.gold_preference is not None and spec.gold_preference not in PREFERENCES:
            raise InvalidInput(
                f"queries[{i}].gold_preference {spec.gold_preference!r}: expected 1.0, 0.5 or 0.0"
            )
        if spec.key is not None:
            if spec.key in keys:
                raise InvalidInput(f"queries[{i}]: key {spec.key!r} appears twice")
            keys[spec.key] = i
    _check_runs(session, {s.run_id for s in specs if s.run_id is not None}, "queries")
    by_key = {q.key: q for q in session.scalars(select(Query).where(Query.key.in_(list(keys))))}
    out: list[tuple[int, bool]] = []
    created = 0
    for spec in specs:
        old = by_key.get(spec.key) if spec.key is not None else None
        if old is not None:
            if (old.segment_a_id, old.segment_b_id) != (spec.segment_a, spec.segment_b):
                raise Conflict(f"query key {spec.key!r} is already registered for another pair")
            out.append((old.id, False))
            continue
        query = Query(
            segment_a_id=spec.segment_a,
            segment_b_id=spec.segment_b,
            priority=spec.priority,
            required_judgements=spec.required_judgements or default_required,
            status="open",
            is_gold=spec.is_gold,
            gold_preference=spec.gold_preference,
            run_id=spec.run_id,
            key=spec.key,
            created_at=now,
        )
        session.add(query)
        session.flush()
        out.append((query.id, True))
        created += 1
    if created:
        audit(session, actor_id, "queries.register", "queries", {"count": created}, now)
    return out


def cancel_query(session: Session, query_id: int, *, actor_id: int, now: datetime) -> Query:
    """Withdraw an open query (no more assignments or judgements). Idempotent."""
    query = session.execute(
        select(Query).where(Query.id == query_id).with_for_update()
    ).scalar_one_or_none()
    if query is None:
        raise NotFound(f"query {query_id} does not exist")
    if query.status == "closed":
        raise Conflict(f"query {query_id} is closed (fully judged); it cannot be cancelled")
    if query.status == "open":
        query.status = "cancelled"
        audit(session, actor_id, "query.cancel", f"query:{query_id}", {}, now)
    return query


@dataclass(frozen=True)
class QueryState:
    """A query and its judgement count (computed)."""

    id: int
    segment_a: str
    segment_b: str
    priority: float
    required_judgements: int
    status: str
    is_gold: bool
    run_id: int | None
    judgements: int


def query_state(session: Session, query_id: int) -> QueryState:
    """One query's registration, status and judgement count; NotFound if unknown."""
    q = session.scalar(select(Query).where(Query.id == query_id))
    if q is None:
        raise NotFound(f"query {query_id} does not exist")
    judged = session.scalar(select(func.count(Judgement.id)).where(Judgement.query_id == q.id))
    return QueryState(
        id=q.id,
        segment_a=q.segment_a_id,
        segment_b=q.segment_b_id,
        priority=q.priority,
        required_judgements=q.required_judgements,
        status=q.status,
        is_gold=q.is_gold,
        run_id=q.run_id,
        judgements=judged or 0,
    )


@dataclass(frozen=True)
class RunStatus:
    run: Run
    segments: int
    queries: dict[str, int]
    judgements: int
    last_judgement_id: int | None


def run_status(session: Session, run_id: int) -> RunStatus:
    """A run's state and its labelling counts (computed)."""
    run = session.get(Run, run_id)
    if run is None:
        raise NotFound(f"run {run_id} does not exist")
    segments = session.scalar(select(func.count(Segment.id)).where(Segment.run_id == run_id))
    by_status = dict(
        session.execute(
            select(Query.status, func.count(Query.id))
            .where(Query.run_id == run_id)
            .group_by(Query.status)
        ).all()
    )
    judged, last = session.execute(
        select(func.count(Judgement.id), func.max(Judgement.id))
        .join(Query, Query.id == Judgement.query_id)
        .where(Query.run_id == run_id)
    ).one()
    return RunStatus(
        run=run,
        segments=segments or 0,
        queries={s: by_status.get(s, 0) for s in ("open", "closed", "cancelled")},
        judgements=judged or 0,
        last_judgement_id=last,
    )
