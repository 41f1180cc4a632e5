"""Routes for admins: rater accounts and invite tokens, and the audit log. The write routes
build their answer inside their write job (:mod:`server.api.respond`)."""

from __future__ import annotations

from fastapi import APIRouter, Response

from server import auth
from server.api import convert, respond, schemas
from server.api.deps import AdminUser, Ctx, Cursor, PathId, StrictRoute, limit_param, links
from server.api.errors import ERROR_RESPONSES

router = APIRouter(tags=["admin"], responses=ERROR_RESPONSES, route_class=StrictRoute)

RaterId = PathId


def invite_text(token: str) -> str:
    return f"send every request with the header 'Authorization: Bearer {token}'"


def invite_url(public_url: str | None, token: str) -> str | None:
    """A link for the web UI. The token rides in the fragment, which browsers never send
    to a server, so it stays out of access logs."""
    return None if not public_url else f"{public_url.rstrip('/')}/#token={token}"


@router.post(
    "/raters",
    response_model=schemas.RaterCreated,
    status_code=201,
    responses={
        409: {"model": schemas.ErrorBody},
        **links(
            201,
            DisableRater=(
                "post",
                "/raters/{rater_id}/disable",
                {"rater_id": "$response.body#/rater/id"},
            ),
        ),
    },
)
def create_rater(body: schemas.RaterIn, user: AdminUser, ctx: Ctx) -> Response:
    """Create an account; the answer holds its token, which is not stored and not shown again."""
    now, public_url = ctx.clock(), ctx.settings.public_url

    def write(session) -> Response:
        rater, token = auth.create_rater(session, body.name, body.role, actor_id=user.id, now=now)
        created = schemas.RaterCreated(
            rater=convert.rater(rater),
            token=token,
            invite=invite_text(token),
            invite_url=invite_url(public_url, token),
        )
        return respond.encode(created, 201)

    return ctx.db.run_write(write)


@router.get("/raters", response_model=list[schemas.RaterOut])
def list_raters(user: AdminUser, ctx: Ctx):
    with ctx.db.read() as session:
        return [convert.rater(r) for r in auth.list_raters(session)]


@router.post(
    "/raters/{rater_id}/disable",
    response_model=schemas.RaterOut,
    responses={404: {"model": schemas.ErrorBody}, 409: {"model": schemas.ErrorBody}},
)
def disable_rater(rater_id: RaterId, user: AdminUser, ctx: Ctx) -> Response:
    """Disable an account: its token stops working immediately."""
    now = ctx.clock()

    def write(session) -> Response:
        rater = auth.disable_rater(session, rater_id, actor_id=user.id, now=now)
        return respond.encode(convert.rater(rater))

    out = ctx.db.run_write(write)
    ctx.principals.forget(rater_id)  # after the commit: no request authenticates them again
    return out


@router.get("/audit", response_model=schemas.AuditPage)
def audit_log(
    user: AdminUser,
    ctx: Ctx,
    after: Cursor = 0,
    limit: limit_param(1000) = 100,
):
    """Audit entries with id > ``after``, oldest first."""
    with ctx.db.read() as session:
        entries = [convert.audit_entry(e) for e in auth.audit_entries(session, after, limit)]
    return schemas.AuditPage(entries=entries, next_cursor=entries[-1].id if entries else after)
