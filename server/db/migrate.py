"""Run the Alembic migrations shipped in :mod:`server.migrations`, without an alembic.ini.

``fapl db upgrade`` calls :func:`upgrade`; ``fapl serve`` and the other commands call
:func:`check_schema` so that a missing or outdated schema is reported as such instead of
as "no such table".
"""

from __future__ import annotations

import io
import logging
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import text

import server.migrations
from server.db.engine import Database
from server.errors import SchemaNotReady

# An arbitrary constant: concurrent `fapl db upgrade`s on one PostgreSQL wait for each other.
_PG_MIGRATION_LOCK = 0x66AB_1DB0


@contextmanager
def _quiet_alembic() -> Iterator[None]:
    """Alembic logs its dialect choice at INFO on every connection; keep reads quiet."""
    logger = logging.getLogger("alembic.runtime.migration")
    level = logger.level
    logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(level)


def include_name(name: str | None, type_: str, parent_names: object) -> bool:
    """Alembic's comparison filter: procrastinate's tables (the job queue on PostgreSQL,
    applied by migration 0004 from procrastinate's own SQL) are not fapl's models."""
    return not (type_ == "table" and (name or "").startswith("procrastinate_"))


def _config() -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(Path(server.migrations.__file__).parent))
    return cfg


def head_revision() -> str:
    """The newest revision id shipped with this code."""
    head = ScriptDirectory.from_config(_config()).get_current_head()
    assert head is not None, "server/migrations/versions holds no revision"
    return head


def current_revision(db: Database) -> str | None:
    """The revision the database is at, or None for a database never upgraded."""
    with _quiet_alembic(), db.engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def upgrade(db: Database, revision: str = "head") -> str:
    """Upgrade the schema to ``revision`` (default: the newest); returns the revision reached.

    Runs in one write transaction (both SQLite and PostgreSQL have transactional DDL), so a
    failed migration leaves the database as it was.
    """
    cfg = _config()
    with db.write() as session:
        conn = session.connection()
        if db.is_postgresql:
            conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_MIGRATION_LOCK})
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, revision)
    reached = current_revision(db)
    assert reached is not None
    return reached


def upgrade_sql(dialect_name: str, revision: str = "head") -> str:
    """The SQL script that upgrades an empty database of ``dialect_name`` ("sqlite" or
    "postgresql") to ``revision``, for review or for a DBA to apply by hand."""
    if dialect_name not in ("sqlite", "postgresql"):
        raise ValueError(f"dialect {dialect_name!r}: expected 'sqlite' or 'postgresql'")
    out = io.StringIO()
    cfg = Config(output_buffer=out)
    cfg.set_main_option("script_location", str(Path(server.migrations.__file__).parent))
    cfg.attributes["dialect_name"] = dialect_name
    with _quiet_alembic():
        command.upgrade(cfg, revision, sql=True)
    return out.getvalue()


def check_schema(db: Database) -> None:
    """Raise :class:`SchemaNotReady` unless the database is at the shipped head revision."""
    current, head = current_revision(db), head_revision()
    if current == head:
        return
    where = db.url.render_as_string(hide_password=True)
    if current is None:
        raise SchemaNotReady(
            f"database {where} has no fapl schema yet: run `fapl db upgrade --db {where}`"
        )
    raise SchemaNotReady(
        f"database {where} is at schema revision {current!r} but this fapl expects {head!r}: "
        f"run `fapl db upgrade --db {where}`"
    )
