"""Fuzz the published OpenAPI schema with schemathesis (bounded), against the real app on a
real SQLite file and a real PostgreSQL schema: no 5xx, every answer conforms to the schema
(status codes, content types, bodies, headers), requests without a valid token are refused,
and whatever the fuzz got written can be read back through every route.

Two kinds of runs: each operation on its own (positive and negative data), and stateful
scenarios that follow the schema's OpenAPI links (a created job to its reads, status and
cancel; a leased pair to its release; a created rater to disabling it...) plus the links
schemathesis infers.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode

from server import auth
from server.settings import Settings

# Per operation and mode (the module's two backends together take well under a minute).
MAX_EXAMPLES = 12
# Stateful: scenarios per backend, and at most this many calls in one scenario.
STATEFUL_SCENARIOS = 25
STATEFUL_STEPS = 8

# "Schema-valid data must get 2xx/404/409": our API also answers 422 for values that are
# well-typed but wrong in context (a pair of one segment with itself, a run id that does not
# exist, an all-digit rater name); JSON Schema cannot say that, so this check is left out.
EXCLUDED = [schemathesis.checks.positive_data_acceptance]


STOPPED_CLOCK = datetime(2026, 6, 1, 12, 0, tzinfo=UTC)


@dataclass
class Fuzzed:
    app: object
    admin_token: str
    database: object

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.admin_token}"}


def _seed(client, headers) -> None:
    segs = [
        {
            "id": str(i),
            "episode": 0,
            "source": "policy",
            "start_step": 0,
            "length": 4,
            "store_file": "f.mcap",
        }
        for i in range(8)
    ]
    assert client.post("/api/v1/segments", json={"segments": segs}, headers=headers).is_success
    qs = [
        {"segment_a": str(2 * i), "segment_b": str(2 * i + 1), "required_judgements": 2}
        for i in range(4)
    ]
    assert client.post("/api/v1/queries", json={"queries": qs}, headers=headers).is_success
    assert client.post("/api/v1/jobs", json={"kind": "fapl"}, headers=headers).is_success


@pytest.fixture(
    scope="module", params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)]
)
def fuzzed(request, tmp_path_factory):
    """One app over one migrated database, seeded so that ids 1..4 exist."""
    from contextlib import ExitStack

    from conftest import fresh_postgres_schema
    from fastapi.testclient import TestClient

    from server.api import create_app
    from server.db import Database, upgrade

    tmp = tmp_path_factory.mktemp("fuzz")
    (tmp / "store").mkdir()  # an empty segment store: the normal configuration
    with ExitStack() as stack:
        if request.param == "sqlite":
            url = f"sqlite:///{tmp / 'fuzz.sqlite3'}"
        else:
            url = stack.enter_context(fresh_postgres_schema())
        db = Database(url, sqlite_synchronous="NORMAL")
        stack.callback(db.dispose)
        upgrade(db)
        with db.write() as s:
            _, token = auth.create_rater(s, "fuzz-admin", "admin", via="test")
        settings_ = Settings.from_env(
            {}, db_url=url, store_dir=tmp / "store", gold_rate=0.25, export_tmp_dir=tmp / "x"
        )
        # A stopped clock: an answer must not depend on how long the scenario took (a job
        # claimed with a 5 s lease is claimable again once 5 s passed), or Hypothesis
        # cannot replay a scenario.
        app = create_app(settings_, db=db, clock=lambda: STOPPED_CLOCK)
        fuzz = Fuzzed(app=app, admin_token=token, database=db)
        with TestClient(app) as c:
            _seed(c, fuzz.headers)
        yield fuzz


def _schema(app):
    return schemathesis.openapi.from_asgi("/openapi.json", app)


# schemathesis' own pytest integration (``schema.parametrize``) needs pytest internals that
# pytest 9 removed, so each operation gets a Hypothesis test of its own here instead.
@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_api_conforms_to_its_schema(fuzzed, mode):
    operations = [result.ok() for result in _schema(fuzzed.app).get_all_operations()]
    assert len(operations) >= 20
    failures = []
    for operation in operations:

        @given(case=operation.as_strategy(generation_mode=mode))
        @settings(
            max_examples=MAX_EXAMPLES,
            deadline=None,
            derandomize=True,  # the same cases every run: a failure here is reproducible
            suppress_health_check=list(HealthCheck),
            database=None,
        )
        def check(case) -> None:
            case.call_and_validate(headers=fuzzed.headers, excluded_checks=EXCLUDED)

        try:
            check()
        except Unsatisfiable:
            # Negative mode needs something to break; an operation without parameters or
            # body (GET /healthz, POST /pairs/next) has nothing.
            assert mode is GenerationMode.NEGATIVE, operation.label
        except Exception as exc:  # collect every operation's failure, then report them all
            failures.append(f"{operation.label}: {exc}")
    assert not failures, "\n\n".join(failures)
    _read_everything(fuzzed)


def test_stateful_scenarios_follow_the_links(fuzzed):
    schema = _schema(fuzzed.app)
    machine = schema.as_state_machine()
    assert schema.statistic.transitions.total >= 10  # the schema's own links, at least

    class Scenario(machine):
        def setup(self):
            # Every scenario starts from the same data: the answers (and so what the links
            # hand to the next call) must not depend on what earlier scenarios did, or
            # Hypothesis cannot replay a scenario.
            _reset(fuzzed)

        def get_call_kwargs(self, case):
            return {"headers": fuzzed.headers}

        def validate_response(self, response, case, additional_checks=None, **kwargs):
            case.validate_response(response, excluded_checks=EXCLUDED, transport_kwargs=kwargs)

    Scenario.run(
        settings=settings(
            max_examples=STATEFUL_SCENARIOS,
            stateful_step_count=STATEFUL_STEPS,
            deadline=None,
            derandomize=True,
            suppress_health_check=list(HealthCheck),
            database=None,
        )
    )


def _reset(fuzz: Fuzzed) -> None:
    """Delete everything but the admin account, then seed again."""
    from fastapi.testclient import TestClient
    from sqlalchemy import Integer, delete, text

    from server.db.models import (
        Assignment,
        AuditLog,
        Base,
        Judgement,
        Query,
        Rater,
        Run,
        Segment,
    )

    with fuzz.database.write() as s:
        admin = s.query(Rater.id).filter(Rater.name == "fuzz-admin").scalar()
        for table in (Judgement, Assignment, Query, Segment, AuditLog, Run):
            s.execute(delete(table))
        s.execute(delete(Rater).where(Rater.id != admin))
        if s.bind.dialect.name == "postgresql":
            # The runs' procrastinate jobs (the job queue, server.job_queue) go with them.
            s.execute(text("DELETE FROM procrastinate_jobs"))
            # Sequences outlive DELETE: restart them, so every scenario sees the same ids
            # (SQLite reuses max(id) + 1 by itself).
            for table in Base.metadata.sorted_tables:
                column = table.c.get("id")
                if column is not None and isinstance(column.type, Integer):
                    s.execute(
                        text(
                            f"SELECT setval(pg_get_serial_sequence('{table.name}', 'id'), "
                            f"COALESCE((SELECT MAX(id) FROM {table.name}), 0) + 1, false)"
                        )
                    )
    _seed(TestClient(fuzz.app), fuzz.headers)


def _read_everything(fuzz: Fuzzed) -> None:
    """Every row the fuzz got written is served by every read route (a route that cannot
    serve a stored row is the bug the probe found)."""
    from conftest import Api, read_every_route
    from fastapi.testclient import TestClient

    client = TestClient(fuzz.app)
    api = Api(client=client, database=fuzz.database, admin_token=fuzz.admin_token, clock=None)
    assert read_every_route(api) > 20


def test_whatever_the_scenarios_wrote_is_readable_everywhere(fuzzed):
    _read_everything(fuzzed)
