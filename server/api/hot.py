"""A fast lane for the two requests every rater sends in a loop: ``POST /pairs/next`` and
``POST /judgements``.

Through FastAPI a request passes about a dozen ASGI layers (middleware, routers, the
dependency solver) before its handler runs, and each answer comes back through them: under
load that took more of the server's CPU than the database work of the request. The app
(:class:`server.api.app.App`) hands these two requests here first. The lane answers only
the plain case, with the routes' own code and the same answer (status, headers, body):

- no query string; a bearer token whose principal is in the app's token cache
  (:class:`server.auth.PrincipalCache`) with the rater role or above;
- ``/pairs/next``: no body (none, or ``Content-Length: 0``);
- ``/judgements``: a JSON body (content type as :func:`server.api.body.check_content_type`
  accepts) with a ``Content-Length`` within the body limit, that
  :func:`server.api.body.parse_json_body` reads and :class:`server.api.schemas.JudgementIn`
  validates.

Anything else (a token not cached yet, a bad body, a role too low, a chunked body...) goes
on to FastAPI unchanged, with the body it was sent replayed: the refusals, their messages
and the OpenAPI schema are FastAPI's. An error raised by the work itself (a 409 conflict,
a database outage) is answered by the app's own exception handlers.
"""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError
from starlette.requests import Request
from starlette.types import Message, Receive, Scope, Send

from server.api import rater, schemas
from server.api.body import check_content_type, parse_json_body
from server.api.deps import API_PREFIX, AppContext, bearer_digest
from server.errors import DomainError

NEXT_PAIR = f"{API_PREFIX}/pairs/next"
JUDGEMENTS = f"{API_PREFIX}/judgements"
PATHS = frozenset({NEXT_PAIR, JUDGEMENTS})


async def answer(app: Any, scope: Scope, receive: Receive, send: Send) -> Receive | None:
    """Answer a POST to one of :data:`PATHS` if it is the plain case: None once answered;
    otherwise the ``receive`` FastAPI should read the request from (the body this lane
    read, replayed, or the original)."""
    if scope["query_string"]:
        return receive
    ctx: AppContext = app.state.fapl
    authorization = content_type = length = None
    for name, value in scope["headers"]:
        if name == b"authorization":
            authorization = value
        elif name == b"content-type":
            content_type = value
        elif name == b"content-length":
            length = value
        elif name == b"transfer-encoding":
            return receive
    if authorization is None:
        return receive
    try:
        principal = ctx.principals.get(bearer_digest(authorization.decode("latin-1")))
    except DomainError:
        return receive
    if principal is None or not principal.has_role("rater"):
        return receive

    if scope["path"] == NEXT_PAIR:
        if length not in (None, b"0"):
            return receive
        work = rater.lease_next_pair(ctx, principal)
    else:
        if length is None or content_type is None:
            return receive
        try:
            size = int(length)
            check_content_type(content_type.decode("latin-1"))
        except (ValueError, DomainError):
            return receive
        if size > ctx.settings.max_body_bytes:
            return receive
        body = await _read_body(receive)
        if body is None:  # the client went away
            return None
        replay = _replaying(body, receive)
        try:
            value = parse_json_body(body)
            judgement = schemas.JudgementIn.model_validate(value)
        except (DomainError, ValidationError, ValueError):
            return replay
        work = rater.store_judgement(ctx, principal, judgement)

    try:
        response = await work
    except Exception as exc:
        response = await _handle(app, scope, receive, exc)
    await response(scope, receive, send)
    return None


async def _read_body(receive: Receive) -> bytes | None:
    chunks = []
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            return None
        chunks.append(message.get("body", b""))
        if not message.get("more_body", False):
            return b"".join(chunks)


def _replaying(body: bytes, receive: Receive) -> Receive:
    sent = False

    async def replay() -> Message:
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return replay


async def _handle(app: Any, scope: Scope, receive: Receive, exc: Exception):
    """The response the app's exception handler for ``exc`` gives (the class's nearest
    registered handler, as Starlette looks it up); re-raises if there is none."""
    handlers = app.exception_handlers
    for cls in type(exc).__mro__:
        handler = handlers.get(cls)
        if handler is not None:
            return await handler(Request(scope, receive), exc)
    raise exc
