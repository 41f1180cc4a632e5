"""ORM rows and service results → response models (one function per shape)."""

from __future__ import annotations

from urllib.parse import quote

from server.api import schemas
from server.api.deps import API_PREFIX
from server.assignment import Lease
from server.db.models import AuditLog, Rater, Run
from server.judgements import JudgementRecord
from server.registry import QueryState, RunStatus


def replay_url(segment_id: str) -> str:
    """The API path that streams a segment's step records."""
    return f"{API_PREFIX}/segments/{quote(segment_id, safe='')}/records"


def pair(lease: Lease) -> schemas.Pair:
    def ref(segment_id: str, length: int) -> schemas.SegmentRef:
        return schemas.SegmentRef(id=segment_id, length=length, replay_url=replay_url(segment_id))

    return schemas.Pair(
        query_id=lease.query_id,
        display_order=lease.display_order,
        segment_a=ref(lease.segment_a_id, lease.length_a),
        segment_b=ref(lease.segment_b_id, lease.length_b),
        leased_at=lease.leased_at,
        expires_at=lease.expires_at,
    )


def judgement(j: JudgementRecord, created: bool) -> schemas.JudgementOut:
    """What the rater who submitted it is told: not whether the pair was gold."""
    return schemas.JudgementOut(
        id=j.id,
        query_id=j.query_id,
        preference=j.preference,
        display_order=j.display_order,
        created_at=j.created_at,
        created=created,
    )


def judgement_record(j: JudgementRecord) -> schemas.JudgementRecord:
    """The operator's (trainer's) view: every field of the record."""
    return schemas.JudgementRecord.model_validate(j, from_attributes=True)


def query(q: QueryState) -> schemas.QueryOut:
    return schemas.QueryOut.model_validate(q, from_attributes=True)


def run_status(st: RunStatus) -> schemas.RunStatusOut:
    return schemas.RunStatusOut(
        id=st.run.id,
        kind=st.run.kind,
        status=st.run.status,
        message=st.run.message,
        segments=st.segments,
        queries=st.queries,
        judgements=st.judgements,
        last_judgement_id=st.last_judgement_id,
    )


def job(run: Run) -> schemas.Job:
    return schemas.Job(
        id=run.id,
        kind=run.kind,
        config=run.config,
        status=run.status,
        created_by=run.created_by,
        worker=run.worker,
        message=run.message,
        created_at=run.created_at,
        started_at=run.started_at,
        finished_at=run.finished_at,
        attempt=run.attempt,
        heartbeat_at=run.heartbeat_at,
        lease_expires_at=run.lease_expires_at,
        progress=run.progress,
    )


def rater(r: Rater) -> schemas.RaterOut:
    return schemas.RaterOut(
        id=r.id, name=r.name, role=r.role, disabled=r.disabled, created_at=r.created_at
    )


def audit_entry(e: AuditLog) -> schemas.AuditEntry:
    return schemas.AuditEntry(
        id=e.id, actor_id=e.actor_id, action=e.action, target=e.target, details=e.details, at=e.at
    )
