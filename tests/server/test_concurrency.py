"""Many raters at once against a real ``fapl serve`` (uvicorn subprocess, loopback), on
SQLite and PostgreSQL: no pair goes to more than K raters, no rater gets a pair twice, and
every acknowledged judgement is stored exactly once."""

from __future__ import annotations

import threading
from collections import Counter, defaultdict

import httpx
import numpy as np
from conftest import seed_over_http
from sqlalchemy import func, select

from server.db import Database
from server.db.models import Judgement, Query

N_RATERS = 20
N_QUERIES = 30
K = 3


def _auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _setup(base_url: str, admin_token: str) -> list[str]:
    """Register segments and queries and create the raters; returns their tokens."""
    return seed_over_http(
        base_url, admin_token, n_queries=N_QUERIES, k=K, n_raters=N_RATERS, prefix="c"
    )


def test_concurrent_raters_against_fapl_serve(db_url, tmp_path, served):
    with served(db_url, tmp_path, "--gold-rate", "0", "--lease-seconds", "600") as srv:
        tokens = _setup(srv.base_url, srv.admin_token)
        start = threading.Barrier(N_RATERS + 8)
        given: dict[int, list[int]] = defaultdict(list)  # rater -> query ids handed to them
        acked: dict[int, list[int]] = defaultdict(list)  # rater -> judgement ids acknowledged
        errors: list[BaseException] = []

        def rater(i: int) -> None:
            rng = np.random.default_rng(1000 + i)
            try:
                with httpx.Client(base_url=srv.base_url, headers=_auth(tokens[i]), timeout=60) as c:
                    start.wait()
                    while True:
                        r = c.post("/api/v1/pairs/next")
                        assert r.status_code == 200, r.text
                        pair = r.json()["pair"]
                        if pair is None:
                            break
                        if rng.random() < 0.3:  # asking again while holding: same pair
                            assert c.post("/api/v1/pairs/next").json()["pair"] == pair
                        given[i].append(pair["query_id"])
                        body = {
                            "query_id": pair["query_id"],
                            "label": [[1, 0], [0.5, 0.5], [0, 1]][int(rng.integers(3))],
                            "display_order": pair["display_order"],
                            "time_to_decide_ms": int(rng.integers(200, 5000)),
                        }
                        r = c.post("/api/v1/judgements", json=body)
                        assert r.status_code == 201, r.text
                        acked[i].append(r.json()["id"])
                        if rng.random() < 0.3:  # a client retry: same judgement back
                            again = c.post("/api/v1/judgements", json=body)
                            assert again.status_code == 200
                            assert again.json()["id"] == r.json()["id"]
            except BaseException as exc:  # reported by the main thread
                errors.append(exc)

        # Meanwhile one extra rater double-clicks "next" from 8 connections at once.
        double = {"pairs": [], "errors": []}
        with httpx.Client(base_url=srv.base_url, headers=_auth(srv.admin_token), timeout=30) as c:
            clicker = c.post("/api/v1/raters", json={"name": "double-clicker"}).json()["token"]

        def click() -> None:
            try:
                with httpx.Client(base_url=srv.base_url, headers=_auth(clicker), timeout=60) as c:
                    start.wait()
                    double["pairs"].append(c.post("/api/v1/pairs/next").json()["pair"])
            except BaseException as exc:
                double["errors"].append(exc)

        threads = [threading.Thread(target=rater, args=(i,)) for i in range(N_RATERS)]
        threads += [threading.Thread(target=click) for _ in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        assert not any(t.is_alive() for t in threads)
        assert errors == [] and double["errors"] == []

        # The double-clicker got one pair, the same on all 8 connections.
        assert len({p["query_id"] for p in double["pairs"]}) == 1
        held = double["pairs"][0]["query_id"]

        # No rater was handed the same pair twice; no pair went to more than K raters.
        for i, qids in given.items():
            assert len(qids) == len(set(qids)), f"rater {i} got a pair twice: {qids}"
        per_query = Counter(q for qids in given.values() for q in set(qids))
        assert max(per_query.values()) <= K
        # Every slot was used: K judgements per query except the one the clicker holds.
        assert sum(per_query.values()) == N_QUERIES * K - 1
        assert per_query[held] == K - 1

        # Every acknowledged judgement is in the database exactly once, and nothing else.
        acked_ids = [j for ids in acked.values() for j in ids]
        assert len(acked_ids) == len(set(acked_ids)) == N_QUERIES * K - 1
        with httpx.Client(base_url=srv.base_url, headers=_auth(srv.admin_token), timeout=30) as c:
            seen, cursor = [], 0
            while page := c.get(f"/api/v1/judgements?after={cursor}&limit=17").json()["judgements"]:
                seen += [j["id"] for j in page]
                cursor = page[-1]["id"]
        assert seen == sorted(acked_ids)

    assert srv.process.returncode == 0  # SIGTERM shuts the server down cleanly

    db = Database(db_url)
    try:
        with db.read() as s:
            dupes = s.execute(
                select(Judgement.query_id, Judgement.rater_id, func.count())
                .group_by(Judgement.query_id, Judgement.rater_id)
                .having(func.count() > 1)
            ).all()
            assert dupes == []
            statuses = Counter(s.scalars(select(Query.status)))
        assert statuses == {"closed": N_QUERIES - 1, "open": 1}
    finally:
        db.dispose()
