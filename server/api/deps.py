"""Request dependencies and the route class: the app's context, the role policy and the
query-parameter check applied to every route.

Routers declare who may call them with one of the ``*User`` annotations below, e.g.::

    @router.get("/things")
    def things(user: OperatorUser, ctx: Ctx) -> ...

FastAPI resolves the annotation to the :class:`RoleBearer` for that role: a missing,
unknown or disabled token is a 401, a role below the minimum a 403, before the handler
runs. Tokens are cached for a few seconds (:class:`server.auth.PrincipalCache` states the
bound). Every router uses :class:`StrictRoute`, which refuses undeclared query
parameters and unreadable bodies.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from datetime import datetime
from typing import Annotated, Any

from fastapi import Depends, Path, Query, Request, Response, Security
from fastapi.routing import APIRoute
from fastapi.security import HTTPBearer
from starlette.concurrency import run_in_threadpool

from server.api import schemas
from server.api.body import JSONBodyRequest
from server.auth import (
    Principal,
    PrincipalCache,
    authenticate_digest,
    hash_token,
    require_role,
)
from server.db.engine import Database
from server.errors import (
    BadRequest,
    InvalidInput,
    Unauthenticated,
    Unavailable,
    UnsupportedMediaType,
)
from server.export.scratch import ExportScratch
from server.settings import Settings
from server.store import SegmentStore

log = logging.getLogger(__name__)

API_PREFIX = "/api/v1"

# Ids and counts in paths and query strings: plain decimal digits only ("1.0", "+1", "true"
# are refused; pydantic alone would read "1.0" and "+1" as 1).
# (The bounds go first: after a validator, FastAPI would publish them as "ge"/"le", which
# JSON Schema does not know, instead of "minimum"/"maximum".)
PathId = Annotated[int, Path(ge=1, le=schemas.INT32_MAX), schemas.Digits]
Cursor = Annotated[int, Query(ge=0, le=schemas.INT32_MAX, description="cursor"), schemas.Digits]
OptionalId = Annotated[int | None, Query(ge=1, le=schemas.INT32_MAX), schemas.Digits]


def links(status: int, **targets: tuple[str, str, dict[str, str]]) -> dict[int, dict]:
    """OpenAPI links of a route's ``status`` answer: ``name=(method, path, parameters)``
    with ``path`` below :data:`API_PREFIX` and parameter values as runtime expressions
    (``"$response.body#/id"``). Clients and schemathesis' stateful tests follow them from
    what a route creates to the routes that read or change it."""
    out = {}
    for name, (method, path, parameters) in targets.items():
        pointer = (API_PREFIX + path).replace("~", "~0").replace("/", "~1")
        out[name] = {"operationRef": f"#/paths/{pointer}/{method}", "parameters": parameters}
    return {status: {"links": out}}


def limit_param(maximum: int) -> Any:
    """A page size in the query string, 1..``maximum``."""
    return Annotated[int, Query(ge=1, le=maximum), schemas.Digits]


BEARER_SCHEME_NAME = "bearer"
BEARER_DESCRIPTION = "A fapl token (`fapl raters add NAME --role ROLE` prints one)."


@dataclass
class AppContext:
    """Everything a request handler may use; one per app, on ``app.state.fapl``."""

    settings: Settings
    db: Database
    clock: Callable[[], datetime]
    # The segment store, opened on first use by segment_store().
    store: Any = field(default=None, repr=False)
    _store_lock: threading.Lock = field(default_factory=threading.Lock, repr=False)
    # Tokens authenticated recently; routes that disable a rater or change a role call
    # principals.forget(rater_id).
    principals: PrincipalCache = field(default_factory=PrincipalCache, repr=False)
    # Where Parquet exports are written before they are sent (swept on start).
    scratch: ExportScratch = field(default_factory=ExportScratch, repr=False)

    def look_up_principal(self, digest: str) -> Principal:
        """Authenticate a token digest against the database and cache the answer."""
        generation = self.principals.generation
        with self.db.engine.connect() as conn:
            principal = authenticate_digest(conn, digest)
        self.principals.put(digest, principal, generation)
        return principal

    def segment_store(self) -> SegmentStore:
        """The app's :class:`server.store.SegmentStore`, opened once and shared (opening it
        removes writers' stale temporary files).

        Raises Unavailable (503) if the store cannot be opened (a missing directory or
        prefix, an unreachable or unknown URL, its fsspec backend not installed), so a
        misconfigured ``--store`` is reported as such instead of as a 500. The message does
        not name the directory or URL (clients have no business knowing the server's
        paths); the log does.
        """
        if self.store is not None:
            return self.store
        with self._store_lock:
            if self.store is None:
                try:
                    self.store = SegmentStore(
                        self.settings.store_dir, on_corrupt="skip", paths_in_errors=False
                    )
                except (FileNotFoundError, NotADirectoryError) as exc:
                    log.error("cannot open the segment store: %s", exc)
                    raise Unavailable(
                        "the segment store is not available (its directory does not exist; "
                        "the server log names it)"
                    ) from exc
                except (OSError, ImportError, ValueError) as exc:
                    # A URL store: unreachable, refused, or its backend not installed.
                    log.error("cannot open the segment store: %s", exc)
                    raise Unavailable(
                        "the segment store is not available (it cannot be opened; the server "
                        "log says why)"
                    ) from exc
        return self.store


async def get_context(request: Request) -> AppContext:
    # async: FastAPI would run a plain function in the thread pool, a wasted thread hop.
    return request.app.state.fapl


Ctx = Annotated[AppContext, Depends(get_context)]


def bearer_digest(authorization: str | None) -> str:
    """The token digest of an ``Authorization: Bearer <token>`` header value; Unauthenticated
    (401) if there is none or it is malformed."""
    scheme, _, token = (authorization or "").partition(" ")
    token = token.strip()
    if not token or scheme.lower() != "bearer":
        raise Unauthenticated(
            "missing or malformed Authorization header: expected 'Bearer <token>'"
        )
    return hash_token(token)


class RoleBearer(HTTPBearer):
    """The bearer-token security scheme of the OpenAPI schema, which also authenticates the
    caller and checks that their role is ``minimum`` or above; the route gets the
    :class:`Principal`.

    One dependency per route instead of a scheme plus a checker: FastAPI's dependency
    solving costs more per request than the cached token check itself. Every instance
    documents the same scheme (``bearer``), so the schema names one.

    A token seen in the last few seconds is answered from the app's
    :class:`server.auth.PrincipalCache` without a thread hop; any other token is looked up
    in the database in the thread pool.
    """

    def __init__(self, minimum: str) -> None:
        super().__init__(
            auto_error=False, scheme_name=BEARER_SCHEME_NAME, description=BEARER_DESCRIPTION
        )
        self.minimum = minimum
        self.__name__ = f"require_{minimum}"  # as a function dependency would be named

    async def __call__(self, request: Request) -> Principal:  # type: ignore[override]
        digest = bearer_digest(request.headers.get("authorization"))
        ctx: AppContext = request.app.state.fapl
        principal = ctx.principals.get(digest)
        if principal is None:
            principal = await run_in_threadpool(ctx.look_up_principal, digest)
        return require_role(principal, self.minimum)

    def __repr__(self) -> str:
        return f"RoleBearer({self.minimum!r})"


require_rater = RoleBearer("rater")
require_operator = RoleBearer("operator")
require_admin = RoleBearer("admin")

RaterUser = Annotated[Principal, Security(require_rater)]
OperatorUser = Annotated[Principal, Security(require_operator)]
AdminUser = Annotated[Principal, Security(require_admin)]


# id(dependant) -> (dependant, the query parameter names it and its dependencies declare)
_DECLARED_QUERY: dict[int, tuple[Any, frozenset[str]]] = {}


def _declared_query_parameters(dependant: Any) -> frozenset[str]:
    cached = _DECLARED_QUERY.get(id(dependant))
    if cached is not None and cached[0] is dependant:
        return cached[1]
    known: set[str] = set()
    stack = [dependant]
    while stack:  # the route's own query parameters and those of its dependencies
        d = stack.pop()
        known.update(p.alias for p in d.query_params)
        stack.extend(d.dependencies)
    names = frozenset(known)
    _DECLARED_QUERY[id(dependant)] = (dependant, names)
    return names


def reject_unknown_query_parameters(request: Request) -> None:
    """Refuse query parameters the route does not declare (``?afer=5`` must not silently
    mean "from the start")."""
    route = request.scope.get("route")
    dependant = getattr(route, "dependant", None)
    if dependant is None:
        return
    known = _declared_query_parameters(dependant)
    unknown = sorted(set(request.query_params) - known)
    if unknown:
        expected = ", ".join(sorted(known)) or "none"
        raise InvalidInput(f"unknown query parameter(s) {unknown}: this route takes {expected}")


class StrictRoute(APIRoute):
    """An APIRoute that checks a request before FastAPI solves the route's dependencies:

    - the query string (:func:`reject_unknown_query_parameters`), only when there is one;
    - on routes with a body, the body itself (:class:`server.api.body.JSONBodyRequest`:
      content type, encoding, JSON). A body that cannot be read is refused only after the
      caller is authenticated, so a request without a valid token gets its 401 (or 403)
      whatever its body says.
    """

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()
        bearer = next(
            (d.call for d in self.dependant.dependencies if isinstance(d.call, RoleBearer)),
            None,
        )
        has_body = self.body_field is not None

        async def strict_handler(request: Request) -> Response:
            if request.scope.get("query_string"):
                reject_unknown_query_parameters(request)
            if has_body:
                request = JSONBodyRequest(request.scope, request.receive)
                try:
                    await request.check_body()
                except (BadRequest, UnsupportedMediaType):
                    if bearer is not None:
                        await bearer(request)  # 401/403 first
                    raise
            return await handler(request)

        return strict_handler
