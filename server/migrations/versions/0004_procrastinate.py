"""The job queue on PostgreSQL: procrastinate's schema, and ``runs.queue_job_id``.

On PostgreSQL this applies procrastinate's own schema SQL (``procrastinate.schema
.SchemaManager.get_schema()``, the schema of procrastinate's migrations up to
:data:`server.job_queue.PROCRASTINATE_SCHEMA_MIGRATION`) in the database's current schema,
then puts the jobs already there into procrastinate's queue through procrastinate's own
functions: a running job's procrastinate job is deferred and fetched (``doing``; its lease
decides as before when it is taken over), a queued one's deferred (``todo``). On SQLite,
where the ``runs`` table stays the queue, only the column is added.

A procrastinate release that adds a schema migration needs a revision of its own that
applies it (``tests/server/test_job_queue.py`` fails until then; pyproject pins the range).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-17
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None

# Existing jobs into procrastinate's queue, oldest first; running ones first, each fetched
# straight after it is deferred (nothing else of its queue is todo yet), so each becomes
# `doing` as its run is running. As server.job_queue.ProcrastinateQueue defers them.
_QUEUE_EXISTING_JOBS = """
DO $$
DECLARE
    r record;
    ids bigint[];
    fetched bigint;
BEGIN
    FOR r IN SELECT id, kind, status FROM runs WHERE status IN ('running', 'queued')
             ORDER BY status = 'queued', id LOOP
        ids := procrastinate_defer_jobs_v1(ARRAY[ROW(
            r.kind, 'fapl.run_job', 0, 'run:' || r.id, 'run:' || r.id,
            jsonb_build_object('run_id', r.id), NULL
        )]::procrastinate_job_to_defer_v1[]);
        UPDATE runs SET queue_job_id = ids[1] WHERE id = r.id;
        IF r.status = 'running' THEN
            SELECT id INTO fetched FROM procrastinate_fetch_job_v2(ARRAY[r.kind]::varchar[], NULL);
            IF fetched IS DISTINCT FROM ids[1] THEN
                RAISE 'run %: procrastinate fetched job % instead of %', r.id, fetched, ids[1];
            END IF;
        END IF;
    END LOOP;
END;
$$;
"""

# Everything procrastinate's schema creates, by kind and name prefix (for downgrade).
_DROP_PROCRASTINATE = """
DO $$
DECLARE
    f record;
BEGIN
    DROP TABLE IF EXISTS procrastinate_events, procrastinate_periodic_defers,
        procrastinate_jobs, procrastinate_workers CASCADE;
    FOR f IN SELECT p.oid::regprocedure AS sig FROM pg_proc p
             WHERE p.pronamespace = current_schema()::regnamespace
               AND p.proname LIKE 'procrastinate\\_%' LOOP
        EXECUTE 'DROP FUNCTION ' || f.sig || ' CASCADE';
    END LOOP;
    DROP TYPE IF EXISTS procrastinate_job_status, procrastinate_job_event_type,
        procrastinate_job_to_defer_v1 CASCADE;
END;
$$;
"""


def _execute(sql: str) -> None:
    """Run ``sql`` as written. Its ``%`` (procrastinate's RAISE formats) must reach the
    script single (text() would double them) and psycopg doubled (it is handed parameters;
    procrastinate's own ``apply_schema`` doubles them too)."""
    context = op.get_context()
    if context.as_sql:
        context.impl.static_output(sql.strip() + "\n")
    else:
        op.get_bind().exec_driver_sql(sql.replace("%", "%%"))


def upgrade() -> None:
    with op.batch_alter_table("runs") as batch:
        batch.add_column(sa.Column("queue_job_id", sa.BigInteger(), nullable=True))
    op.create_index("ix_runs_queue_job_id", "runs", ["queue_job_id"], unique=True)
    if op.get_context().dialect.name != "postgresql":
        return
    from procrastinate.schema import SchemaManager

    _execute(SchemaManager.get_schema())
    _execute(_QUEUE_EXISTING_JOBS)


def downgrade() -> None:
    if op.get_context().dialect.name == "postgresql":
        _execute(_DROP_PROCRASTINATE)
    op.drop_index("ix_runs_queue_job_id", table_name="runs")
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("queue_job_id")
