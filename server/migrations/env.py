"""Alembic environment for the preference DB.

Run programmatically by :mod:`server.db.migrate` (``fapl db upgrade``); no alembic.ini is
needed. Online, the caller passes an open SQLAlchemy connection in
``config.attributes["connection"]``; offline (``fapl db upgrade --sql``), the dialect name
in ``config.attributes["dialect_name"]`` and the SQL goes to ``config.output_buffer``.
"""

from __future__ import annotations

from alembic import context

from server.db.migrate import include_name
from server.db.models import Base

target_metadata = Base.metadata


def run_migrations_online() -> None:
    connection = context.config.attributes.get("connection")
    if connection is None:
        raise RuntimeError(
            "server.migrations must be run through server.db.migrate.upgrade(), which passes "
            "a connection; there is no alembic.ini"
        )
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        # SQLite cannot ALTER most constraints in place; batch mode rebuilds the table.
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
        include_name=include_name,
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_offline() -> None:
    dialect = context.config.attributes.get("dialect_name")
    if dialect is None:
        raise RuntimeError("offline migrations need config.attributes['dialect_name']")
    context.configure(
        dialect_name=dialect,
        target_metadata=target_metadata,
        literal_binds=True,
        render_as_batch=dialect == "sqlite",
    )
    with context.begin_transaction():
        context.run_migrations()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
