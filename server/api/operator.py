"""Routes for operators: create, list, inspect and cancel training jobs. The write routes
build their answer inside their write job (:mod:`server.api.respond`)."""

from __future__ import annotations

from fastapi import APIRouter, Response

from server import jobs
from server.api import convert, respond, schemas
from server.api.deps import Ctx, OperatorUser, PathId, StrictRoute, limit_param, links
from server.api.errors import ERROR_RESPONSES

router = APIRouter(tags=["operator"], responses=ERROR_RESPONSES, route_class=StrictRoute)

JobId = PathId


_JOB_ID = {"job_id": "$response.body#/id"}
_RUN_ID = {"run_id": "$response.body#/id"}


@router.post(
    "/jobs",
    response_model=schemas.Job,
    status_code=201,
    responses=links(
        201,
        GetJob=("get", "/jobs/{job_id}", _JOB_ID),
        CancelJob=("post", "/jobs/{job_id}/cancel", _JOB_ID),
        GetRunStatus=("get", "/runs/{run_id}/status", _RUN_ID),
        ReportRunStatus=("post", "/runs/{run_id}/status", _RUN_ID),
    ),
)
def create_job(body: schemas.JobIn, user: OperatorUser, ctx: Ctx) -> Response:
    """Queue a training job; a trainer worker claims it (POST /jobs/claim)."""
    now = ctx.clock()

    def write(session) -> Response:
        run = jobs.create_job(session, body.kind, body.config, actor_id=user.id, now=now)
        return respond.encode(convert.job(run), 201)

    return ctx.db.run_write(write)


@router.get("/jobs", response_model=list[schemas.Job])
def list_jobs(
    user: OperatorUser,
    ctx: Ctx,
    status: schemas.RunStatusName | None = None,
    limit: limit_param(1000) = 100,
):
    """Jobs, newest first."""
    with ctx.db.read() as session:
        return [convert.job(r) for r in jobs.list_jobs(session, status, limit)]


@router.get(
    "/jobs/{job_id}", response_model=schemas.Job, responses={404: {"model": schemas.ErrorBody}}
)
def get_job(job_id: JobId, user: OperatorUser, ctx: Ctx):
    with ctx.db.read() as session:
        return convert.job(jobs.get_job(session, job_id))


@router.post(
    "/jobs/{job_id}/cancel",
    response_model=schemas.Job,
    responses={404: {"model": schemas.ErrorBody}, 409: {"model": schemas.ErrorBody}},
)
def cancel_job(job_id: JobId, user: OperatorUser, ctx: Ctx) -> Response:
    """Cancel a queued or running job; its open queries are withdrawn."""
    now = ctx.clock()

    def write(session) -> Response:
        run = jobs.cancel_job(session, job_id, actor_id=user.id, now=now)
        return respond.encode(convert.job(run))

    return ctx.db.run_write(write)
