"""Two ``fapl serve`` processes on one PostgreSQL, serving the same raters at once: every
rater's requests alternate between the two servers (and one rater double-clicks "next" on
both), and every guarantee holds across processes: no pair out to more than K raters, no
rater given a pair twice, one lease per rater at a time, every acknowledged judgement
stored exactly once, and a trainer polling the cursor through either server sees each one
once, in order.

(On SQLite the service is one process: a second one would work, through SQLite's file lock,
but is not a supported deployment; see docs/server.md.)"""

from __future__ import annotations

import itertools
import threading
from collections import Counter, defaultdict

import httpx
import numpy as np
import pytest
from conftest import seed_over_http
from sqlalchemy import func, select

from server.db import Database
from server.db.models import Assignment, Judgement, Query

pytestmark = pytest.mark.postgres

N_RATERS = 16
N_QUERIES = 30
K = 3


def _auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def test_two_servers_on_one_postgresql_keep_every_guarantee(postgres_schema, tmp_path, served):
    with (
        postgres_schema() as url,
        served(url, tmp_path, "--gold-rate", "0", admin_name="root-1", log_name="a.log") as a,
        served(url, tmp_path, "--gold-rate", "0", admin_name="root-2", log_name="b.log") as b,
    ):
        bases = [a.base_url, b.base_url]
        tokens = seed_over_http(
            a.base_url, a.admin_token, n_queries=N_QUERIES, k=K, n_raters=N_RATERS + 1, prefix="t"
        )
        clicker = tokens.pop()

        start = threading.Barrier(N_RATERS + 8)
        given: dict[int, list[int]] = defaultdict(list)
        acked: dict[int, list[int]] = defaultdict(list)
        errors: list[BaseException] = []

        def rater(i: int) -> None:
            rng = np.random.default_rng(2000 + i)
            clients = [
                httpx.Client(base_url=base, headers=_auth(tokens[i]), timeout=60) for base in bases
            ]
            turn = itertools.cycle(clients[:: 1 if i % 2 else -1])  # each request: the other
            try:
                start.wait()
                while True:
                    r = next(turn).post("/api/v1/pairs/next")
                    assert r.status_code == 200, r.text
                    pair = r.json()["pair"]
                    if pair is None:
                        break
                    # Asking the other server while holding: the same pair, same expiry.
                    assert next(turn).post("/api/v1/pairs/next").json()["pair"] == pair
                    given[i].append(pair["query_id"])
                    body = {
                        "query_id": pair["query_id"],
                        "label": [1, 0.5, 0][int(rng.integers(3))],
                        "display_order": pair["display_order"],
                        "time_to_decide_ms": int(rng.integers(100, 3000)),
                    }
                    r = next(turn).post("/api/v1/judgements", json=body)
                    assert r.status_code == 201, r.text
                    acked[i].append(r.json()["id"])
                    if rng.random() < 0.3:  # a retry that lands on the other server
                        again = next(turn).post("/api/v1/judgements", json=body)
                        assert again.status_code == 200 and again.json()["id"] == r.json()["id"]
            except BaseException as exc:
                errors.append(exc)
            finally:
                for client in clients:
                    client.close()

        clicks: list = []

        def click(base: str) -> None:
            try:
                with httpx.Client(base_url=base, headers=_auth(clicker), timeout=60) as c:
                    start.wait()
                    clicks.append(c.post("/api/v1/pairs/next").json()["pair"])
            except BaseException as exc:
                errors.append(exc)

        threads = [threading.Thread(target=rater, args=(i,)) for i in range(N_RATERS)]
        threads += [threading.Thread(target=click, args=(bases[j % 2],)) for j in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=180)
        assert not any(t.is_alive() for t in threads)
        assert errors == [], errors[:3]

        # One lease per rater, whichever server they asked: the clicker holds one pair.
        assert len(clicks) == 8 and len({p["query_id"] for p in clicks}) == 1
        held = clicks[0]["query_id"]
        # No rater was handed a pair twice; no pair went to more than K raters.
        for i, qids in given.items():
            assert len(qids) == len(set(qids)), f"rater {i} got a pair twice: {qids}"
        per_query = Counter(q for qids in given.values() for q in set(qids))
        assert max(per_query.values()) <= K
        assert sum(per_query.values()) == N_QUERIES * K - 1 and per_query[held] == K - 1

        # Every acknowledged judgement is stored once; the cursor through either server
        # sees each exactly once, in id order.
        acked_ids = sorted(j for ids in acked.values() for j in ids)
        assert len(acked_ids) == len(set(acked_ids)) == N_QUERIES * K - 1
        for srv in (a, b):
            with httpx.Client(base_url=srv.base_url, headers=_auth(srv.admin_token)) as c:
                seen, cursor = [], 0
                while page := c.get(f"/api/v1/judgements?after={cursor}&limit=13").json()[
                    "judgements"
                ]:
                    seen += [j["id"] for j in page]
                    cursor = page[-1]["id"]
            assert seen == acked_ids

        db = Database(url)
        try:
            with db.read() as s:
                dupes = s.execute(
                    select(Judgement.query_id, Judgement.rater_id, func.count())
                    .group_by(Judgement.query_id, Judgement.rater_id)
                    .having(func.count() > 1)
                ).all()
                assert dupes == []
                over_k = s.execute(
                    select(Query.id)
                    .join(Judgement, Judgement.query_id == Query.id)
                    .group_by(Query.id, Query.required_judgements)
                    .having(func.count() > Query.required_judgements)
                ).all()
                assert over_k == []
                live = s.execute(
                    select(Assignment.rater_id, func.count())
                    .where(Assignment.state == "leased")
                    .group_by(Assignment.rater_id)
                    .having(func.count() > 1)
                ).all()
                assert live == []  # nobody holds two leases
                statuses = Counter(s.scalars(select(Query.status)))
            assert statuses == {"closed": N_QUERIES - 1, "open": 1}
        finally:
            db.dispose()
    assert a.process.returncode == 0 and b.process.returncode == 0
