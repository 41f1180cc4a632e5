"""The one place where errors become HTTP responses.

Domain errors (:mod:`server.errors`, including the segment store's subclasses) map to a
status by their class; request validation errors (malformed JSON, wrong types, unknown
fields) to 422; anything else is logged with its traceback and answered with a bare 500.
A database that cannot be reached (stopped, restarting: :mod:`server.db.availability`) is
a 503 ``database_unavailable`` with a ``Retry-After``, never a 500. Every error body is
``{"detail": ..., "code": ...}`` (:class:`server.api.schemas.ErrorBody`).
"""

from __future__ import annotations

import logging
import sqlite3

import psycopg
from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import SQLAlchemyError
from starlette.exceptions import HTTPException as StarletteHTTPException

from server.api.schemas import ErrorBody
from server.db.availability import DATABASE_UNAVAILABLE, database_unavailable
from server.errors import (
    BadRequest,
    Conflict,
    DomainError,
    Forbidden,
    InvalidInput,
    NotFound,
    SchemaNotReady,
    Unauthenticated,
    Unavailable,
    UnsupportedMediaType,
)

log = logging.getLogger(__name__)

STATUS_BY_ERROR: tuple[tuple[type[DomainError], int], ...] = (
    (BadRequest, 400),
    (Unauthenticated, 401),
    (Forbidden, 403),
    (NotFound, 404),
    (Conflict, 409),
    (UnsupportedMediaType, 415),
    (InvalidInput, 422),
    (SchemaNotReady, 503),
    (Unavailable, 503),
)

# Documented on every route, so the OpenAPI schema says what a client may meet.
ERROR_RESPONSES: dict[int | str, dict] = {
    400: {
        "model": ErrorBody,
        "description": "the body cannot be read as JSON: not UTF-8, not JSON, NaN or a "
        "number too large, nested too deeply",
    },
    401: {"model": ErrorBody, "description": "missing, unknown or disabled token"},
    403: {"model": ErrorBody, "description": "your role does not allow this"},
    413: {"model": ErrorBody, "description": "request body too large"},
    415: {"model": ErrorBody, "description": "a body not sent as application/json"},
    422: {"model": ErrorBody, "description": "malformed or invalid request"},
    503: {
        "model": ErrorBody,
        "description": "the database cannot be reached (database_unavailable) or the store "
        "or schema is not ready: send the request again after Retry-After seconds",
    },
}

#: Seconds a client is asked to wait before it sends a request again after a 503.
RETRY_AFTER_S = 1


def status_for(error: DomainError) -> int:
    for cls, status in STATUS_BY_ERROR:
        if isinstance(error, cls):
            return status
    return 400


def error_response(status: int, detail: object, code: str) -> JSONResponse:
    headers = None
    if status == 401:
        headers = {"WWW-Authenticate": "Bearer"}
    elif status == 503:
        headers = {"Retry-After": str(RETRY_AFTER_S)}
    return JSONResponse(
        status_code=status,
        content={"detail": jsonable_encoder(detail), "code": code},
        headers=headers,
    )


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(DomainError)
    async def _domain(_request: Request, exc: DomainError) -> JSONResponse:
        return error_response(status_for(exc), exc.message, exc.code)

    @app.exception_handler(RequestValidationError)
    async def _validation(_request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{k: v for k, v in e.items() if k in ("loc", "msg", "type")} for e in exc.errors()]
        return error_response(422, errors, "invalid_request")

    @app.exception_handler(StarletteHTTPException)
    async def _http(_request: Request, exc: StarletteHTTPException) -> JSONResponse:
        return error_response(exc.status_code, exc.detail, "http_error")

    async def _database(request: Request, exc: Exception) -> JSONResponse:
        if database_unavailable(exc):
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            log.warning(
                "%s %s: the database is unavailable: %s", request.method, request.url.path, first
            )
            return error_response(503, DATABASE_UNAVAILABLE, "database_unavailable")
        log.exception("database error in %s %s", request.method, request.url.path)
        return error_response(500, "internal server error (logged)", "internal")

    # The DB-API's own errors too: the writer runs some statements on the raw connection.
    for cls in (SQLAlchemyError, sqlite3.Error, psycopg.Error):
        app.add_exception_handler(cls, _database)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        if database_unavailable(exc):
            return await _database(request, exc)
        log.exception("unhandled error in %s %s", request.method, request.url.path)
        return error_response(500, "internal server error (logged)", "internal")
