"""Routes for learning curves: a trainer worker reports points of its run's curves, the
operators' UI reads them after a cursor (operator role both ways).

Names are free (``[a-z0-9_.]``, at most 64 characters); the UI plots ``success_rate``,
``discomfort_frequency``, ``reward_model_accuracy`` and ``labels_used``.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Response
from pydantic import BaseModel, Field
from sqlalchemy import insert, select

from server.api import respond, schemas
from server.api.deps import Ctx, Cursor, OperatorUser, PathId, StrictRoute, limit_param
from server.api.errors import ERROR_RESPONSES
from server.db.models import Run, RunMetric
from server.errors import NotFound

router = APIRouter(tags=["runs"], responses=ERROR_RESPONSES, route_class=StrictRoute)

RunId = PathId
NOT_FOUND = {404: {"model": schemas.ErrorBody}}


class MetricPointIn(schemas.Request):
    step: schemas.Count
    name: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[a-z0-9_.]+$")]
    value: Annotated[float, Field(allow_inf_nan=False)]


class MetricsIn(schemas.Request):
    points: Annotated[list[MetricPointIn], Field(min_length=1, max_length=10_000)]


class MetricsAdded(BaseModel):
    added: int


class MetricPointOut(BaseModel):
    id: int = Field(description="cursor: pass the last one as ?after=")
    step: int
    name: str
    value: float


class MetricsPage(BaseModel):
    points: list[MetricPointOut]
    next_cursor: int


def _check_run(session, run_id: int) -> None:
    if session.scalar(select(Run.id).where(Run.id == run_id)) is None:
        raise NotFound(f"run {run_id} does not exist")


@router.post("/runs/{run_id}/metrics", response_model=MetricsAdded, responses=NOT_FOUND)
def report_metrics(run_id: RunId, body: MetricsIn, user: OperatorUser, ctx: Ctx) -> Response:
    """Add points to a run's learning curves (all or none)."""
    now = ctx.clock()
    rows = [{"run_id": run_id, "at": now, **p.model_dump()} for p in body.points]

    def add(session) -> Response:  # the answer is built inside the write (server.api.respond)
        _check_run(session, run_id)
        session.execute(insert(RunMetric), rows)
        return respond.encode(MetricsAdded(added=len(rows)))

    return ctx.db.run_write(add)


@router.get("/runs/{run_id}/metrics", response_model=MetricsPage, responses=NOT_FOUND)
def read_metrics(
    run_id: RunId,
    user: OperatorUser,
    ctx: Ctx,
    after: Cursor = 0,
    limit: limit_param(10_000) = 5000,
):
    """A run's learning-curve points with id > ``after``, oldest first."""
    with ctx.db.read() as session:
        _check_run(session, run_id)
        rows = session.execute(
            select(RunMetric.id, RunMetric.step, RunMetric.name, RunMetric.value)
            .where(RunMetric.run_id == run_id, RunMetric.id > after)
            .order_by(RunMetric.id)
            .limit(limit)
        ).all()
    points = [MetricPointOut(id=r.id, step=r.step, name=r.name, value=r.value) for r in rows]
    return MetricsPage(points=points, next_cursor=points[-1].id if points else after)
