"""Routes for raters (any authenticated role): who am I, next pair, judge, skip, progress,
and the replay data of a segment."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query, Response
from fastapi.responses import StreamingResponse
from pydantic import BaseModel, Field

from server import assignment
from server.api import convert, respond, schemas
from server.api.deps import (
    AppContext,
    Ctx,
    PathId,
    RaterUser,
    StrictRoute,
    limit_param,
    links,
)
from server.api.errors import ERROR_RESPONSES
from server.api.replay import View, stream_segment, view_for
from server.auth import Principal

router = APIRouter(tags=["rater"], responses=ERROR_RESPONSES, route_class=StrictRoute)

QueryId = PathId
SegmentIdPath = Annotated[str, Path(min_length=1, max_length=200, pattern=r"^[^\x00]*$")]


@router.get("/me", response_model=schemas.Me)
async def me(user: RaterUser) -> schemas.Me:
    """The caller's own account."""
    return schemas.Me(id=user.id, name=user.name, role=user.role)


# The hot routes are coroutines: their DB work is a Core-only (orm=False) job for the
# database's one writer (Database.run_write_async; on SQLite the event loop runs it itself),
# awaited without a thread-pool hop, and answered after its commit. The job builds the
# answer (respond.encode) before it returns, inside the transaction: see server.api.respond.


@router.post(
    "/pairs/next",
    response_model=schemas.NextPair,
    responses=links(
        200,
        ReleasePair=(
            "post",
            "/pairs/{query_id}/release",
            {"query_id": "$response.body#/pair/query_id"},
        ),
    ),
)
async def next_pair(user: RaterUser, ctx: Ctx) -> Response:
    """Lease the next pair to judge, or return the one you already hold.

    The segments are in DB order (A, B); show them in ``display_order``.
    """
    return await lease_next_pair(ctx, user)


async def lease_next_pair(ctx: AppContext, user: Principal) -> Response:
    """What POST /pairs/next does once the caller is known (also the fast lane's,
    :mod:`server.api.hot`)."""
    s, now = ctx.settings, ctx.clock()

    def job(conn) -> Response:
        lease = assignment.next_pair(
            conn, user.id, now=now, lease_seconds=s.lease_seconds, gold_rate=s.gold_rate
        )
        return respond.encode(schemas.NextPair(pair=None if lease is None else convert.pair(lease)))

    return await ctx.db.run_write_async(job, orm=False)


@router.post(
    "/pairs/{query_id}/release",
    response_model=schemas.Released,
    responses={404: {"model": schemas.ErrorBody}, 409: {"model": schemas.ErrorBody}},
)
async def release(query_id: QueryId, user: RaterUser, ctx: Ctx) -> Response:
    """Skip a leased pair: it goes back to the pool and is not offered to you again."""
    now = ctx.clock()

    def job(conn) -> Response:
        released = assignment.release(conn, user.id, query_id, now=now)
        return respond.encode(schemas.Released(query_id=query_id, released=released))

    return await ctx.db.run_write_async(job, orm=False)


@router.post(
    "/judgements",
    response_model=schemas.JudgementOut,
    status_code=201,
    responses={
        200: {"model": schemas.JudgementOut, "description": "an identical repeat: stored once"},
        404: {"model": schemas.ErrorBody, "description": "no such query"},
        409: {"model": schemas.ErrorBody, "description": "closed, not yours, or a changed label"},
    },
)
async def submit(body: schemas.JudgementIn, user: RaterUser, ctx: Ctx) -> Response:
    """Store your judgement of a leased pair. Submitting the same answer again is safe: it
    returns the stored judgement (status 200) instead of storing a second one."""
    return await store_judgement(ctx, user, body)


async def store_judgement(ctx: AppContext, user: Principal, body: schemas.JudgementIn) -> Response:
    """What POST /judgements does with a valid body once the caller is known (also the fast
    lane's, :mod:`server.api.hot`)."""
    now = ctx.clock()

    def job(conn) -> Response:
        result = assignment.submit(
            conn,
            user.id,
            body.query_id,
            preference=body.preference,
            display_order=body.display_order,
            time_to_decide_ms=body.time_to_decide_ms,
            now=now,
        )
        out = convert.judgement(result.judgement, result.created)
        return respond.encode(out, 201 if result.created else 200)

    return await ctx.db.run_write_async(job, orm=False)


@router.get("/me/progress", response_model=schemas.Progress)
def progress(user: RaterUser, ctx: Ctx) -> schemas.Progress:
    """Your own counts: judged, skipped, still available, and the pair you hold."""
    with ctx.db.read() as session:
        p = assignment.progress(session, user.id, now=ctx.clock())
        current = None if p.current is None else convert.pair(p.current)
    return schemas.Progress(
        judged=p.judged, skipped=p.skipped, available=p.available, current=current
    )


class UpcomingPair(BaseModel):
    query_id: int
    display_order: schemas.DisplayOrder = Field(description="the order you would see it in")
    segment_a: str = Field(description="segment id (DB order)")
    segment_b: str = Field(description="segment id (DB order)")


class Upcoming(BaseModel):
    segments: list[str] = Field(
        description="segment ids of the pairs you would most likely be given next (a hint "
        "for prefetching their replay; nothing is leased)"
    )
    pairs: list[UpcomingPair] = Field(
        description="those pairs, the one POST /pairs/next would most likely lease you "
        "next first (unless another rater takes it meanwhile; nothing is leased)"
    )


@router.get("/pairs/upcoming", response_model=Upcoming)
def upcoming(user: RaterUser, ctx: Ctx, limit: limit_param(10) = 2) -> Upcoming:
    """The next pairs you would likely get after the one you hold, so a UI can fetch their
    replay while you judge, and show the first one as soon as you answered (the web UI's
    prefetch): the best ``limit`` ordinary pairs and, where gold pairs are mixed in, the
    best gold one; the one your next turn asks for first."""
    with ctx.db.read() as session:
        ups = assignment.upcoming_pairs(
            session, user.id, now=ctx.clock(), limit=limit, gold_rate=ctx.settings.gold_rate
        )
    segments = dict.fromkeys(s for u in ups for s in (u.segment_a_id, u.segment_b_id))
    return Upcoming(
        segments=list(segments),
        pairs=[
            UpcomingPair(
                query_id=u.query_id,
                display_order=u.display_order,
                segment_a=u.segment_a_id,
                segment_b=u.segment_b_id,
            )
            for u in ups
        ],
    )


@router.get(
    # :path: a segment id may hold "/" (e.g. run-3/ep12/40+25), which arrives as %2F and is
    # decoded before routing.
    "/segments/{segment_id:path}/records",
    response_class=StreamingResponse,
    responses={
        200: {
            "description": "the segment's step records, one JSON object per line",
            "content": {"application/x-ndjson": {}},
        },
        403: {"model": schemas.ErrorBody, "description": "view=full asked by a rater"},
        404: {"model": schemas.ErrorBody, "description": "no such segment"},
        503: {"model": schemas.ErrorBody, "description": "the segment store is unavailable"},
    },
)
def segment_records(
    segment_id: SegmentIdPath,
    user: RaterUser,
    ctx: Ctx,
    view: Annotated[
        View | None,
        Query(
            description="rater: what the replay shows (positions, headings, field of view, "
            "goal, collisions; no rewards or scores), the only view raters get; full: the "
            "trainer's whole record (operator role). Default: rater for raters, full for "
            "operators and admins."
        ),
    ] = None,
) -> StreamingResponse:
    """Stream a registered segment's steps (JSON lines) from the segment store, in the
    view the caller may see (docs/server.md, "Replay records")."""
    return stream_segment(ctx, segment_id, view_for(user, view))
