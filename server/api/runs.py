"""Routes for runs (operator role; the trainer is their client): register segments and
queries in bulk, read judgements after a cursor and the raters' agreement with gold pairs,
claim jobs and report a run's status."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response

from server import jobs, registry
from server.agreement import gold_scores_from_db
from server.api import convert, respond, schemas
from server.api.deps import (
    Ctx,
    Cursor,
    OperatorUser,
    OptionalId,
    PathId,
    StrictRoute,
    limit_param,
    links,
)
from server.api.errors import ERROR_RESPONSES
from server.judgements import max_id, read_after

router = APIRouter(tags=["runs"], responses=ERROR_RESPONSES, route_class=StrictRoute)

RunId = QueryId = PathId
NOT_FOUND = {404: {"model": schemas.ErrorBody}}
CONFLICT = {409: {"model": schemas.ErrorBody}}

# Every write route builds its answer inside its write job (server.api.respond).


@router.post("/segments", response_model=schemas.SegmentsOut, responses=CONFLICT)
def register_segments(body: schemas.SegmentsIn, user: OperatorUser, ctx: Ctx) -> Response:
    """Register segments already written to the store (all or none; retry-safe)."""
    specs = [registry.SegmentSpec(**s.model_dump()) for s in body.segments]
    now = ctx.clock()

    def write(session) -> Response:
        created, existing = registry.register_segments(session, specs, actor_id=user.id, now=now)
        return respond.encode(schemas.SegmentsOut(registered=created, existing=existing))

    return ctx.db.run_write(write)


_FIRST_QUERY = {"query_id": "$response.body#/queries/0/id"}


@router.post(
    "/queries",
    response_model=schemas.QueriesOut,
    responses={
        **CONFLICT,
        **links(
            200,
            GetQuery=("get", "/queries/{query_id}", _FIRST_QUERY),
            CancelQuery=("post", "/queries/{query_id}/cancel", _FIRST_QUERY),
        ),
    },
)
def register_queries(body: schemas.QueriesIn, user: OperatorUser, ctx: Ctx) -> Response:
    """Register pairs to be judged (all or none). A query with a known ``key`` is not
    registered again; its id is returned with ``created: false``."""
    specs = [registry.QuerySpec(**q.model_dump()) for q in body.queries]
    now, k = ctx.clock(), ctx.settings.default_required_judgements

    def write(session) -> Response:
        out = registry.register_queries(
            session, specs, default_required=k, actor_id=user.id, now=now
        )
        registered = [schemas.QueryRegistered(id=i, created=c) for i, c in out]
        return respond.encode(schemas.QueriesOut(queries=registered))

    return ctx.db.run_write(write)


@router.get("/queries/{query_id}", response_model=schemas.QueryOut, responses=NOT_FOUND)
def get_query(query_id: QueryId, user: OperatorUser, ctx: Ctx):
    """One query's state and its judgement count."""
    with ctx.db.read() as session:
        return convert.query(registry.query_state(session, query_id))


@router.post(
    "/queries/{query_id}/cancel",
    response_model=schemas.QueryOut,
    responses={**NOT_FOUND, **CONFLICT},
)
def cancel_query(query_id: QueryId, user: OperatorUser, ctx: Ctx) -> Response:
    """Withdraw an open query: no further assignments or judgements."""
    now = ctx.clock()

    def write(session) -> Response:
        registry.cancel_query(session, query_id, actor_id=user.id, now=now)
        session.flush()
        return respond.encode(convert.query(registry.query_state(session, query_id)))

    return ctx.db.run_write(write)


@router.get("/judgements", response_model=schemas.JudgementPage)
def judgements(
    user: OperatorUser,
    ctx: Ctx,
    after: Cursor = 0,
    limit: limit_param(10_000) = 1000,
    run_id: OptionalId = None,
):
    """Judgements with id > ``after`` in id order. Ids are committed in increasing order,
    so passing back ``next_cursor`` never skips one."""
    with ctx.db.read() as session:
        rows = read_after(session, after, limit, run_id=run_id)
    return schemas.JudgementPage(
        judgements=[convert.judgement_record(r) for r in rows],
        next_cursor=rows[-1].id if rows else after,
    )


@router.get("/gold-agreement", response_model=schemas.GoldAgreementOut)
def gold_agreement(
    user: OperatorUser,
    ctx: Ctx,
    as_of: Annotated[
        int | None,
        Query(ge=0, le=schemas.INT32_MAX, description="count judgements with id <= this"),
        schemas.Digits,
    ] = None,
):
    """Each rater's agreement with the gold pairs (of every run), over the judgements with
    id <= ``as_of`` (default: the newest). Raters are named by id, as in the judgements;
    those without a gold judgement are left out. As of a cursor the answer never changes."""
    with ctx.db.read() as session:
        if as_of is None:
            as_of = max_id(session)
        scores = gold_scores_from_db(session, as_of_judgement_id=as_of)
    return schemas.GoldAgreementOut(
        as_of_judgement_id=as_of,
        raters=[
            schemas.GoldRaterOut(
                rater_id=g.rater,
                n_gold=g.n_gold,
                gold_agreement=g.gold_agreement,
                gold_mean_abs_diff=g.gold_mean_abs_diff,
            )
            for g in scores
        ],
    )


@router.get("/runs/{run_id}/status", response_model=schemas.RunStatusOut, responses=NOT_FOUND)
def run_status(run_id: RunId, user: OperatorUser, ctx: Ctx):
    """A run's status and labelling counts."""
    with ctx.db.read() as session:
        return convert.run_status(registry.run_status(session, run_id))


@router.post(
    "/runs/{run_id}/status",
    response_model=schemas.RunStatusOut,
    responses={**NOT_FOUND, **CONFLICT},
)
def report_status(
    run_id: RunId, body: schemas.RunStatusIn, user: OperatorUser, ctx: Ctx
) -> Response:
    """A worker reports its run as running (with a message), done or failed."""
    now = ctx.clock()

    def write(session) -> Response:
        jobs.update_status(
            session,
            run_id,
            body.status,
            message=body.message,
            actor_id=user.id,
            now=now,
            worker=body.worker,
            attempt=body.attempt,
        )
        session.flush()
        return respond.encode(convert.run_status(registry.run_status(session, run_id)))

    return ctx.db.run_write(write)


@router.post(
    "/jobs/claim",
    response_model=schemas.JobClaim,
    responses=links(
        200,
        GetJob=("get", "/jobs/{job_id}", {"job_id": "$response.body#/job/id"}),
        ReportRunStatus=("post", "/runs/{run_id}/status", {"run_id": "$response.body#/job/id"}),
    ),
)
def claim(body: schemas.ClaimIn, user: OperatorUser, ctx: Ctx) -> Response:
    """A trainer worker leases a running job whose lease ran out (its worker died;
    ``attempt`` grows), else the oldest queued one, for ``lease_s`` seconds, or gets null.
    If the answer cannot be built, the claim is rolled back: the job stays as it was."""
    now = ctx.clock()

    def write(session) -> Response:
        run = jobs.claim_job(
            session, body.worker, actor_id=user.id, now=now, kind=body.kind, lease_s=body.lease_s
        )
        return respond.encode(schemas.JobClaim(job=None if run is None else convert.job(run)))

    return ctx.db.run_write(write)


@router.post(
    "/jobs/{job_id}/heartbeat",
    response_model=schemas.HeartbeatOut,
    responses={**NOT_FOUND, **CONFLICT},
)
def heartbeat(job_id: RunId, body: schemas.HeartbeatIn, user: OperatorUser, ctx: Ctx) -> Response:
    """The worker holding a job renews its lease and reports progress. ``stop`` is true once
    an operator cancelled the job; 409 when another attempt holds it (stop, write nothing)."""
    now = ctx.clock()

    def write(session) -> Response:
        run = jobs.heartbeat(
            session,
            job_id,
            worker=body.worker,
            attempt=body.attempt,
            progress=body.progress,
            message=body.message,
            now=now,
            lease_s=body.lease_s,
        )
        return respond.encode(
            schemas.HeartbeatOut(job=convert.job(run), stop=run.status == "cancelled")
        )

    return ctx.db.run_write(write)
