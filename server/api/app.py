"""The application factory: ``create_app(settings)`` builds one FastAPI app.

Nothing is created at import time: the database handle, the clock and the segment store
belong to the app object (``app.state.fapl``), so tests can build as many independent apps
as they like.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from datetime import datetime
from typing import Any

from fastapi import FastAPI
from sqlalchemy import text
from starlette.concurrency import run_in_threadpool
from starlette.types import Receive, Scope, Send

from server.api import admin, admin_data, demonstrations, home, hot, metrics, operator, rater, runs
from server.api.deps import API_PREFIX, AppContext, StrictRoute
from server.api.errors import ERROR_RESPONSES, install_error_handlers
from server.api.middleware import BodySizeLimit
from server.db.engine import Database
from server.db.migrate import check_schema
from server.db.models import utcnow
from server.errors import Unavailable
from server.export.scratch import ExportScratch
from server.settings import Settings

log = logging.getLogger(__name__)

# Every router of the API, in the order the schema lists them: a plain list, so that a
# renamed or missing module fails loudly here instead of silently dropping its routes.
ROUTERS = (
    rater.router,
    demonstrations.router,
    runs.router,
    metrics.router,
    operator.router,
    admin.router,
    admin_data.router,
)


class App(FastAPI):
    """The FastAPI app, with the raters' two looping requests offered to the fast lane
    (:mod:`server.api.hot`) first; whatever it does not answer FastAPI serves as usual."""

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "POST" and scope["path"] in hot.PATHS:
            receive = await hot.answer(self, scope, receive, send)
            if receive is None:
                return
        await super().__call__(scope, receive, send)


async def _probe_ui(url: str) -> dict[str, Any]:
    """Whether the web UI at ``url`` serves its page (within a second)."""
    import httpx

    try:
        async with httpx.AsyncClient(timeout=1.0) as client:
            r = await client.get(url)
    except httpx.HTTPError as exc:
        return {"url": url, "status": "unreachable", "error": type(exc).__name__}
    return {"url": url, "status": "ok" if r.status_code == 200 else f"http {r.status_code}"}


def create_app(
    settings: Settings,
    *,
    db: Database | None = None,
    clock: Callable[[], datetime] = utcnow,
    check: bool = True,
) -> FastAPI:
    """Build the HTTP API.

    Parameters
    ----------
    settings: the service settings (database URL, lease length, gold rate, body limit...).
    db: an open :class:`Database` to use; by default one is opened from ``settings.db_url``
        and disposed of when the app shuts down.
    clock: returns the current aware UTC datetime (tests pass a controllable one).
    check: refuse to build the app unless the schema is at the shipped revision.
    """
    owns_db = db is None
    if db is None:
        db = Database(settings.db_url, sqlite_synchronous=settings.sqlite_synchronous)
    if check:
        try:
            check_schema(db)
        except Exception:
            if owns_db:
                db.dispose()
            raise

    context = AppContext(
        settings=settings, db=db, clock=clock, scratch=ExportScratch(settings.export_tmp_dir)
    )

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        start_up_sweeps(context)
        yield
        if owns_db:
            db.dispose()

    app = App(
        title="fapl labelling service",
        version="1",
        summary="Pairwise preference labelling for socially aware robot navigation.",
        description=(
            "Raters judge pairs of trajectory segments; the trainer registers pairs and polls "
            "judgements. Preferences are P(A better than B) in DB order: 1, 0.5 or 0. "
            "Every /api/v1 route needs a bearer token; roles rater < operator < admin."
        ),
        openapi_url="/openapi.json",
        lifespan=lifespan,
    )
    # Every route refuses undeclared query parameters; the routers use the same class.
    app.router.route_class = StrictRoute
    app.state.fapl = context
    install_error_handlers(app)
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)

    for router in ROUTERS:
        app.include_router(router, prefix=API_PREFIX)
    app.include_router(home.router)  # GET /: where the docs and the token are

    @app.get("/healthz", tags=["health"], include_in_schema=True)
    async def healthz() -> dict[str, Any]:
        """Liveness for load balancers and compose healthchecks (no data, no token). With a
        web UI configured (``--ui-url``), ``ui`` says whether it answers too."""
        if not settings.ui_url:
            return {"status": "ok"}
        return {"status": "ok", "ui": await _probe_ui(settings.ui_url)}

    @app.get(
        "/readyz",
        tags=["health"],
        include_in_schema=True,
        responses={503: ERROR_RESPONSES[503]},
    )
    async def readyz() -> dict[str, Any]:
        """Readiness for load balancers (no token): 200 once this process can reach its
        database, 503 ``database_unavailable`` while it cannot (the process itself stays
        up, and ready again by itself when the database is back)."""
        await run_in_threadpool(_ping, db)
        return {"status": "ok", "database": "ok"}

    return app


def _ping(db: Database) -> None:
    with db.read() as session:
        session.execute(text("SELECT 1"))


def start_up_sweeps(ctx: AppContext) -> None:
    """Remove what a crash left behind: export files in the scratch directory whose process
    is gone, and the segment writers' stale temporary files (opening the store does that,
    and indexes it for the first replay). A store directory that does not exist yet is no
    error here: its routes answer 503 until it does."""
    ctx.scratch.sweep()
    try:
        ctx.segment_store()
    except Unavailable:
        log.warning("the segment store is not available yet; replay and export answer 503")
