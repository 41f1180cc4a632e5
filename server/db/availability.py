"""Which database errors mean "the database cannot be reached right now, retry".

While PostgreSQL is stopped or restarting, every request that touches the database fails
with a connection error. The API answers those with 503 ``database_unavailable`` (and a
``Retry-After``) instead of a 500, and the clients (raters, workers, the UI) wait and send
again: nothing they hold is lost. The pool checks each connection before handing it out
(``pool_pre_ping``), so the service recovers by itself when the database is back.

Only errors about the *connection* count: a refused or broken connection, a server shutting
down or starting up, and on SQLite a database locked by another process for longer than the
busy timeout. A bad statement, a constraint violation or a bug stays a 500.
"""

from __future__ import annotations

import sqlite3

from sqlalchemy.exc import DBAPIError
from sqlalchemy.exc import TimeoutError as PoolTimeout

__all__ = ["DATABASE_UNAVAILABLE", "database_unavailable"]

#: The message a client gets with the 503 (``code`` ``database_unavailable``).
DATABASE_UNAVAILABLE = "the database is unavailable; retry"

# SQLSTATE classes / codes of a connection that is gone or not possible yet: 08 connection
# exception; 57P01 admin_shutdown (pg_ctl stop -m fast), 57P02 crash_shutdown, 57P03
# cannot_connect_now (starting up or shutting down).
_SQLSTATE_CLASSES = ("08",)
_SQLSTATES = frozenset({"57P01", "57P02", "57P03"})
_SQLITE_BUSY = frozenset({sqlite3.SQLITE_BUSY, sqlite3.SQLITE_LOCKED})


def database_unavailable(error: BaseException | None) -> bool:
    """True if ``error`` (or what it was raised from) says the database cannot be reached."""
    seen = 0
    while error is not None and seen < 5:
        if _is_outage(error):
            return True
        error = error.__cause__
        seen += 1
    return False


def _is_outage(error: BaseException) -> bool:
    if isinstance(error, PoolTimeout):  # every pooled connection is stuck waiting on it
        return True
    if isinstance(error, DBAPIError):
        if error.connection_invalidated:
            return True
        error = error.orig
    if isinstance(error, sqlite3.OperationalError):
        return getattr(error, "sqlite_errorcode", None) in _SQLITE_BUSY
    try:
        import psycopg
    except ImportError:  # pragma: no cover - psycopg is a dependency
        return False
    if isinstance(error, psycopg.InterfaceError):  # "the connection is closed"
        return True
    if isinstance(error, psycopg.OperationalError):
        state = getattr(error, "sqlstate", None)
        # No SQLSTATE: the client library's own failure (refused, reset, server gone).
        return state is None or state in _SQLSTATES or state[:2] in _SQLSTATE_CLASSES
    return False
