"""The fast lane (server/api/hot.py) answers exactly as FastAPI would.

Two services on two identical databases are driven through the same labelling session with
the same clock: on one the fast lane may answer (it does once the rater's token is cached),
on the other every request goes to FastAPI. Every
answer -- status, body bytes, content type -- must be the same, the lane must have answered
on one side and never on the other, and the two databases must end with the same
judgements, queries and assignments (leases).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import Clock, fresh_postgres_schema, make_segments, migrated
from sqlalchemy import select

from server import auth
from server.api import hot
from server.db.models import Base

V = "/api/v1"


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)])
def twin_urls(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[tuple[str, str]]:
    if request.param == "sqlite":
        yield (f"sqlite:///{tmp_path / 'a.sqlite3'}", f"sqlite:///{tmp_path / 'b.sqlite3'}")
    else:
        with fresh_postgres_schema() as a, fresh_postgres_schema() as b:
            yield a, b


@dataclass
class Side:
    client: object
    clock: Clock
    tokens: dict[str, str]


def _rows(db, table: str) -> list[tuple]:
    t = Base.metadata.tables[table]
    with db.read() as session:
        return sorted(tuple(map(repr, r)) for r in session.execute(select(t)).all())


def test_the_fast_lane_answers_as_fastapi_does(twin_urls, tmp_path, monkeypatch):
    from fastapi.testclient import TestClient

    from server.api import create_app
    from server.settings import Settings

    answered = {"lane": 0, "handed_on": 0}
    real_answer = hot.answer
    fastapi_only: list[object] = []  # the apps whose requests never enter the lane

    async def counting(app, scope, receive, send):
        if app in fastapi_only:
            return receive
        out = await real_answer(app, scope, receive, send)
        answered["lane" if out is None else "handed_on"] += 1
        return out

    monkeypatch.setattr(hot, "answer", counting)

    sides: list[Side] = []
    dbs = []
    for url, lane in zip(twin_urls, (True, False), strict=True):
        db = migrated(url)
        dbs.append(db)
        clock = Clock()
        settings = Settings.from_env(
            {},
            db_url=url,
            store_dir=tmp_path / "store",
            gold_rate=0.25,
            default_required_judgements=2,
        )
        app = create_app(settings, db=db, clock=clock)
        if not lane:
            fastapi_only.append(app)
        client = TestClient(app)
        client.__enter__()
        with db.write() as session:
            _, admin = auth.create_rater(session, "admin", "admin", via="test")
        headers = {"Authorization": f"Bearer {admin}"}
        segs = make_segments(12)
        assert (
            client.post(f"{V}/segments", json={"segments": segs}, headers=headers).status_code
            == 200
        )
        queries = [
            {"segment_a": f"seg-{2 * i}", "segment_b": f"seg-{2 * i + 1}", "priority": float(i % 3)}
            for i in range(5)
        ] + [
            {"segment_a": "seg-10", "segment_b": "seg-11", "is_gold": True, "gold_preference": 1.0},
            {"segment_a": "seg-0", "segment_b": "seg-11", "is_gold": True, "gold_preference": 0.5},
        ]
        assert (
            client.post(f"{V}/queries", json={"queries": queries}, headers=headers).status_code
            == 200
        )
        tokens = {}
        for name in ("ann", "bob", "cy"):
            r = client.post(f"{V}/raters", json={"name": name, "role": "rater"}, headers=headers)
            assert r.status_code == 201
            tokens[name] = r.json()["token"]
        sides.append(Side(client, clock, tokens))

    def both(method: str, path: str, name: str, headers: dict | None = None, **kw):
        answers = []
        for side in sides:
            h = {"Authorization": f"Bearer {side.tokens[name]}", **(headers or {})}
            r = side.client.request(method, f"{V}{path}", headers=h, **kw)
            answers.append(r)
        a, b = answers
        assert (a.status_code, a.headers.get("content-type"), a.content) == (
            b.status_code,
            b.headers.get("content-type"),
            b.content,
        ), f"{method} {path} as {name}"
        return a

    labels = {"ann": 1.0, "bob": 0.0, "cy": 0.5}
    for round_ in range(6):
        for name in ("ann", "bob", "cy"):
            r = both("POST", "/pairs/next", name)
            pair = r.json()["pair"]
            if pair is None:
                continue
            body = {
                "query_id": pair["query_id"],
                "label": labels[name],
                "display_order": pair["display_order"],
                "time_to_decide_ms": 900 + round_,
            }
            if name == "cy" and round_ % 3 == 2:
                continue  # holds the lease; it runs out below
            assert both("POST", "/judgements", name, json=body).status_code == 201
            # the same judgement again, a refusal and a bad body: the same answers too
            both("POST", "/judgements", name, json=body)
            both("POST", "/judgements", name, json={**body, "label": 0.7})
            json_type = {"Content-Type": "application/json"}
            for bad in (b"{not json", b'{"query_id": true, "label": 1.0}', b"[]"):
                assert (
                    both("POST", "/judgements", name, content=bad, headers=json_type).status_code
                    >= 400
                )
            both(
                "POST",
                "/judgements",
                name,
                content=b"label=1",
                headers={"Content-Type": "text/plain"},
            )
        for side in sides:
            side.clock.advance(20)

    assert answered["lane"] > 10, answered  # the plain side went through the lane
    assert answered["handed_on"] > 0, answered  # a token not cached yet, the bad bodies
    for table in ("judgements", "queries", "assignments"):
        assert _rows(dbs[0], table) == _rows(dbs[1], table), table
    for side in sides:
        side.client.__exit__(None, None, None)
    for db in dbs:
        db.dispose()
