"""The HTTP API in-process (TestClient over the real app, real SQLite / PostgreSQL)."""

from __future__ import annotations

import json

import pytest
from fastapi.routing import APIRoute

from server.api.deps import API_PREFIX

V = API_PREFIX


def pairs(n: int, k: int = 1, **kw) -> list[dict]:
    return [
        {
            "segment_a": f"seg-{2 * i}",
            "segment_b": f"seg-{2 * i + 1}",
            "required_judgements": k,
            **kw,
        }
        for i in range(n)
    ]


# -- the rater's journey --------------------------------------------------------------------


def test_rater_flow(api):
    api.add_segments(4)
    q1, q2 = api.add_queries(pairs(2, k=2))
    alice = api.add_rater("alice")

    me = api.client.get(f"{V}/me", headers=alice).json()
    assert me["name"] == "alice" and me["role"] == "rater"

    pair = api.next_pair(alice)
    assert pair["query_id"] == q1
    assert pair["display_order"] in ("AB", "BA")
    assert pair["segment_a"]["id"] == "seg-0" and pair["segment_b"]["id"] == "seg-1"
    assert pair["segment_a"]["replay_url"] == f"{V}/segments/seg-0/records"
    assert "source" not in pair["segment_a"] and "is_gold" not in pair  # nothing that biases
    assert api.next_pair(alice) == pair  # idempotent while held

    r = api.judge(alice, pair, label=[0, 1], ms=2345)
    assert r.status_code == 201
    j = r.json()
    assert j["preference"] == 0.0 and j["created"] is True and j["query_id"] == q1

    again = api.judge(alice, pair, label=0.0, ms=9999)  # same answer in the other form
    assert again.status_code == 200
    assert again.json()["id"] == j["id"] and again.json()["created"] is False

    changed = api.judge(alice, pair, label=[1, 0])
    assert changed.status_code == 409 and "cannot be changed" in changed.json()["detail"]

    progress = api.client.get(f"{V}/me/progress", headers=alice).json()
    assert progress == {"judged": 1, "skipped": 0, "available": 1, "current": None}

    second = api.next_pair(alice)
    assert second["query_id"] == q2
    r = api.client.post(f"{V}/pairs/{q2}/release", headers=alice)
    assert r.json() == {"query_id": q2, "released": True}
    assert api.next_pair(alice) is None

    page = api.client.get(f"{V}/judgements", headers=api.admin).json()
    (row,) = page["judgements"]
    assert row["rater_id"] == me["id"] and row["preference"] == 0.0
    assert row["time_to_decide_ms"] == 2345 and row["display_order"] == pair["display_order"]


def test_a_query_closes_after_k_judgements(api):
    api.add_segments(2)
    (q,) = api.add_queries(pairs(1, k=2))
    raters = [api.add_rater(f"r{i}") for i in range(3)]
    for h in raters[:2]:
        assert api.judge(h, api.next_pair(h), 0.5).status_code == 201
    assert api.next_pair(raters[2]) is None
    st = api.client.get(f"{V}/queries/{q}", headers=api.admin).json()
    assert st["status"] == "closed" and st["judgements"] == 2


def test_gold_pairs_are_served_at_the_configured_rate(make_api):
    api = make_api(gold_rate=0.5)
    api.add_segments(8)
    api.add_queries(pairs(2, k=5))
    api.add_queries(
        [
            {
                "segment_a": "seg-4",
                "segment_b": "seg-5",
                "required_judgements": 5,
                "is_gold": True,
                "gold_preference": 1.0,
            },
            {
                "segment_a": "seg-6",
                "segment_b": "seg-7",
                "required_judgements": 5,
                "is_gold": True,
                "gold_preference": 0.0,
            },
        ]
    )
    h = api.add_rater("g")
    served = []
    while (pair := api.next_pair(h)) is not None:
        served.append(pair["segment_a"]["id"] in ("seg-4", "seg-6"))
        assert api.judge(h, pair).status_code == 201
    assert served == [False, True, False, True]


def test_lease_expiry_over_http(make_api, clock):
    api = make_api(gold_rate=0.0, lease_seconds=30)
    api.add_segments(2)
    api.add_queries(pairs(1))
    a, b = api.add_rater("a"), api.add_rater("b")
    held = api.next_pair(a)
    assert api.next_pair(b) is None
    clock.advance(31)
    assert api.next_pair(b)["query_id"] == held["query_id"]
    r = api.judge(a, held)
    assert r.status_code == 409 and "went to other raters" in r.json()["detail"]


# -- roles and tokens -----------------------------------------------------------------------


def _call(client, route: APIRoute, headers: dict) -> int:
    path = V + route.path_format  # {segment_id}, not {segment_id:path}
    for name in route.param_convertors:
        path = path.replace("{" + name + "}", "1")
    method = sorted(route.methods)[0]
    return client.request(method, path, headers=headers).status_code


def _api_routes(app) -> list[APIRoute]:
    """Every route under /api/v1, from the routers the app includes; checked against the
    published schema so that no route escapes the tests below."""
    from server.api.app import ROUTERS

    routes = [r for router in ROUTERS for r in router.routes if isinstance(r, APIRoute)]
    published = {
        (method.upper(), path)
        for path, ops in app.openapi()["paths"].items()
        if path.startswith(V)
        for method in ops
    }
    assert {(m, V + r.path_format) for r in routes for m in r.methods} == published
    return routes


def test_every_api_route_needs_a_token(api):
    routes = _api_routes(api.client.app)
    assert len(routes) >= 20
    for route in routes:
        for headers in ({}, {"Authorization": "Bearer fapl_wrong"}, {"Authorization": "Basic x"}):
            assert _call(api.client, route, headers) == 401, (route.path, headers)


def test_roles_are_enforced_on_every_route(api):
    """A rater reaches only rater routes; an operator everything but admin routes."""
    rater, operator = api.add_rater("rr"), api.add_rater("oo", "operator")
    for route in _api_routes(api.client.app):
        minimum = next(
            d.call.__name__.removeprefix("require_")
            for d in route.dependant.dependencies
            if d.call.__name__.startswith("require_")
        )
        as_rater = _call(api.client, route, rater)
        as_operator = _call(api.client, route, operator)
        if minimum == "rater":
            assert as_rater != 403 and as_operator != 403, route.path
        elif minimum == "operator":
            assert as_rater == 403 and as_operator != 403, route.path
        else:
            assert minimum == "admin"
            assert as_rater == 403 and as_operator == 403, route.path


def test_a_rater_cannot_read_judgements_or_other_raters(api, snapshot):
    api.add_segments(2)
    api.add_queries(pairs(1, k=2))
    a, b = api.add_rater("a"), api.add_rater("b")
    api.judge(a, api.next_pair(a))
    for path in (f"{V}/judgements", f"{V}/judgements?after=0", f"{V}/raters", f"{V}/audit"):
        r = api.client.get(path, headers=b)
        assert r.status_code == 403 and "role" in r.json()["detail"]
    # b's progress says nothing about a's judgement
    assert api.client.get(f"{V}/me/progress", headers=b).json()["judged"] == 0


def test_disabled_raters_lose_access_at_once(api):
    h = api.add_rater("gone")
    assert api.client.get(f"{V}/me", headers=h).status_code == 200
    rid = api.client.get(f"{V}/me", headers=h).json()["id"]
    r = api.client.post(f"{V}/raters/{rid}/disable", headers=api.admin)
    assert r.status_code == 200 and r.json()["disabled"] is True
    r = api.client.get(f"{V}/me", headers=h)
    assert r.status_code == 401 and "disabled" in r.json()["detail"]
    assert r.headers["www-authenticate"] == "Bearer"


def test_admin_routes(api):
    r = api.client.post(f"{V}/raters", json={"name": "op", "role": "operator"}, headers=api.admin)
    assert r.status_code == 201
    body = r.json()
    assert body["token"].startswith("fapl_") and body["token"] in body["invite"]
    assert body["invite_url"] is None
    dup = api.client.post(f"{V}/raters", json={"name": "op"}, headers=api.admin)
    assert dup.status_code == 409
    names = [r["name"] for r in api.client.get(f"{V}/raters", headers=api.admin).json()]
    assert "op" in names
    me = api.client.get(f"{V}/me", headers=api.admin).json()
    self_disable = api.client.post(f"{V}/raters/{me['id']}/disable", headers=api.admin)
    assert self_disable.status_code == 409
    assert api.client.post(f"{V}/raters/9999/disable", headers=api.admin).status_code == 404
    audit = api.client.get(f"{V}/audit", headers=api.admin).json()["entries"]
    assert [e["action"] for e in audit][-1] == "rater.create"
    assert audit[-1]["actor_id"] == me["id"] and audit[-1]["details"]["role"] == "operator"


def test_invite_link_when_a_public_url_is_set(make_api):
    api = make_api(public_url="https://label.example.org/")
    r = api.client.post(f"{V}/raters", json={"name": "x"}, headers=api.admin).json()
    assert r["invite_url"] == f"https://label.example.org/#token={r['token']}"


# -- bad input: a clear 4xx and nothing written ---------------------------------------------


@pytest.fixture
def leased(api):
    """An app with one rater holding a lease on query 1 of 2 (query 2 closed)."""
    api.add_segments(4)
    q1, q2 = api.add_queries(pairs(2, k=1))
    h = api.add_rater("bad")
    other = api.add_rater("other")
    closed = api.next_pair(other)
    assert closed["query_id"] == q1
    assert api.judge(other, closed).status_code == 201  # q1 closed by 'other'
    pair = api.next_pair(h)
    assert pair["query_id"] == q2
    return api, h, pair, q1


def _judgement(pair, **change):
    body = {
        "query_id": pair["query_id"],
        "label": 1.0,
        "display_order": pair["display_order"],
        "time_to_decide_ms": 10,
    }
    body.update(change)
    return body


BAD_JUDGEMENTS = [
    ("label 0.7", {"label": 0.7}, 422, "not a valid preference"),
    ("label [1, 1]", {"label": [1, 1]}, 422, "not a valid pair"),
    ("label [1]", {"label": [1]}, 422, "label"),
    ("label '1'", {"label": "1"}, 422, "label"),
    ("label true", {"label": True}, 422, "label"),
    ("label null", {"label": None}, 422, "label"),
    ("display order LR", {"display_order": "LR"}, 422, "display_order"),
    ("negative time", {"time_to_decide_ms": -1}, 422, "time_to_decide_ms"),
    ("unknown field", {"rating": 5}, 422, "rating"),
    ("unknown query", {"query_id": 777}, 404, "777"),
    ("query id too large", {"query_id": 2**40}, 422, "query_id"),
]


def test_bad_judgements_are_refused_and_write_nothing(leased, snapshot):
    api, h, pair, _ = leased
    before = snapshot(api.database)
    for what, change, status, says in BAD_JUDGEMENTS:
        r = api.client.post(f"{V}/judgements", json=_judgement(pair, **change), headers=h)
        assert r.status_code == status, (what, r.text)
        assert says in json.dumps(r.json()["detail"]), (what, r.json())
        assert snapshot(api.database) == before, what
    # and the valid submission still works afterwards
    assert api.client.post(f"{V}/judgements", json=_judgement(pair), headers=h).status_code == 201


def test_more_bad_requests_write_nothing(leased, snapshot):
    api, h, pair, closed_q = leased
    before = snapshot(api.database)
    c = api.client
    cases = [
        # malformed JSON
        (
            c.post(
                f"{V}/judgements",
                content=b'{"query_id": 1,',
                headers={**h, "content-type": "application/json"},
            ),
            400,
            "not valid JSON",
        ),
        # not JSON at all
        (
            c.post(
                f"{V}/judgements", content=b"label=1", headers={**h, "content-type": "text/plain"}
            ),
            415,
            "text/plain",
        ),
        # a closed query (judged by someone else; never assigned to h)
        (
            c.post(f"{V}/judgements", json=_judgement(pair, query_id=closed_q), headers=h),
            409,
            "closed",
        ),
        # no token / wrong token / wrong scheme
        (c.post(f"{V}/judgements", json=_judgement(pair)), 401, "Authorization"),
        (
            c.post(
                f"{V}/judgements",
                json=_judgement(pair),
                headers={"Authorization": "Bearer fapl_nope"},
            ),
            401,
            "unknown token",
        ),
        (c.post(f"{V}/pairs/next", headers={"Authorization": "Token abc"}), 401, "Bearer"),
        # a rater on admin and trainer routes
        (c.post(f"{V}/raters", json={"name": "evil", "role": "admin"}, headers=h), 403, "admin"),
        (c.post(f"{V}/segments", json={"segments": []}, headers=h), 403, "operator"),
        (c.post(f"{V}/jobs", json={"kind": "fapl"}, headers=h), 403, "operator"),
        # bad admin input
        (c.post(f"{V}/raters", json={"name": "x", "role": "root"}, headers=api.admin), 422, "role"),
        (c.post(f"{V}/raters", json={"name": ""}, headers=api.admin), 422, "name"),
        (c.post(f"{V}/raters", json={"name": "12"}, headers=api.admin), 422, "digits"),
        (c.post(f"{V}/raters", json={"name": "a\u0000b"}, headers=api.admin), 422, "name"),
        # bad trainer input
        (
            c.post(
                f"{V}/queries",
                json={"queries": [{"segment_a": "seg-0", "segment_b": "nope"}]},
                headers=api.admin,
            ),
            422,
            "nope",
        ),
        (
            c.post(
                f"{V}/queries",
                json={"queries": [{"segment_a": "seg-0", "segment_b": "seg-0"}]},
                headers=api.admin,
            ),
            422,
            "both",
        ),
        (
            c.post(
                f"{V}/queries",
                json={"queries": [{"segment_a": "seg-0", "segment_b": "seg-1", "is_gold": True}]},
                headers=api.admin,
            ),
            422,
            "gold",
        ),
        (
            c.post(
                f"{V}/queries",
                json={"queries": [{"segment_a": "seg-0", "segment_b": "seg-1", "priority": "NaN"}]},
                headers=api.admin,
            ),
            422,
            "priority",
        ),
        (
            c.post(
                f"{V}/queries",
                json={"queries": [{"segment_a": "seg-0", "segment_b": "seg-1", "run_id": 42}]},
                headers=api.admin,
            ),
            422,
            "42",
        ),
        (
            c.post(
                f"{V}/segments",
                json={
                    "segments": [
                        {
                            "id": "s",
                            "episode": 0,
                            "source": "dream",
                            "start_step": 0,
                            "length": 1,
                            "store_file": "f",
                        }
                    ]
                },
                headers=api.admin,
            ),
            422,
            "source",
        ),
        (
            c.post(
                f"{V}/segments",
                json={
                    "segments": [
                        {
                            "id": "s",
                            "episode": 0,
                            "source": "policy",
                            "start_step": 0,
                            "length": 1,
                            "store_file": "f",
                            "stats": {"k": "\u0000"},
                        }
                    ]
                },
                headers=api.admin,
            ),
            422,
            "NUL",
        ),
        (
            c.post(f"{V}/jobs", json={"kind": "fapl", "config": []}, headers=api.admin),
            422,
            "config",
        ),
        (c.post(f"{V}/jobs/999/cancel", headers=api.admin), 404, "999"),
        (c.post(f"{V}/pairs/999/release", headers=h), 404, "999"),
        (c.get(f"{V}/judgements?after=-1", headers=api.admin), 422, "after"),
        (c.get(f"{V}/judgements?limit=0", headers=api.admin), 422, "limit"),
        (c.get(f"{V}/runs/5/status", headers=api.admin), 404, "run 5"),
        # a misspelt cursor must not silently mean "from the start"
        (c.get(f"{V}/judgements?afer=5", headers=api.admin), 422, "afer"),
    ]
    for response, status, says in cases:
        assert response.status_code == status, (response.request.url, response.text)
        body = response.json()
        assert set(body) == {"detail", "code"}
        assert says in json.dumps(body["detail"]), (says, body)
    assert snapshot(api.database) == before


def test_a_half_valid_bulk_registration_writes_nothing(api, snapshot):
    api.add_segments(2)
    before = snapshot(api.database)
    good = {"segment_a": "seg-0", "segment_b": "seg-1"}
    bad = {"segment_a": "seg-0", "segment_b": "missing"}
    r = api.client.post(f"{V}/queries", json={"queries": [good, good, bad]}, headers=api.admin)
    assert r.status_code == 422 and "queries[2].segment_b" in r.json()["detail"]
    assert snapshot(api.database) == before


@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
def test_oversized_bodies_are_refused(make_api, snapshot, chunked):
    api = make_api(max_body_bytes=4096)
    before = snapshot(api.database)
    big = json.dumps({"segments": [{"id": "x" * 100}] * 100}).encode()
    assert len(big) > 4096
    if chunked:
        r = api.client.post(
            f"{V}/segments",
            content=iter([big[:3000], big[3000:]]),
            headers={**api.admin, "content-type": "application/json"},
        )
    else:
        r = api.client.post(
            f"{V}/segments", content=big, headers={**api.admin, "content-type": "application/json"}
        )
    assert r.status_code == 413
    assert "4096" in r.json()["detail"]
    assert snapshot(api.database) == before
    # a body under the limit still goes through
    ok = api.client.post(f"{V}/segments", json={"segments": []}, headers=api.admin)
    assert ok.status_code == 422  # validated (empty list), not refused for size


# -- trainer --------------------------------------------------------------------------------


def test_registration_is_retry_safe(api):
    seg = {"episode": 1, "source": "expert", "start_step": 0, "length": 8, "store_file": "d.mcap"}
    body = {"segments": [{"id": f"d{i}", **seg} for i in range(3)]}
    first = api.client.post(f"{V}/segments", json=body, headers=api.admin)
    assert first.json() == {"registered": 3, "existing": 0}
    again = api.client.post(f"{V}/segments", json=body, headers=api.admin)
    assert again.json() == {"registered": 0, "existing": 3}
    changed = {"segments": [{"id": "d1", **seg, "length": 9}]}
    r = api.client.post(f"{V}/segments", json=changed, headers=api.admin)
    assert r.status_code == 409 and "'d1'" in r.json()["detail"]

    q = {"segment_a": "d0", "segment_b": "d1", "key": "run1/pair7", "priority": 0.3}
    one = api.client.post(f"{V}/queries", json={"queries": [q]}, headers=api.admin).json()
    two = api.client.post(f"{V}/queries", json={"queries": [q]}, headers=api.admin).json()
    assert one["queries"][0]["created"] and not two["queries"][0]["created"]
    assert one["queries"][0]["id"] == two["queries"][0]["id"]
    other = {**q, "segment_b": "d2"}
    r = api.client.post(f"{V}/queries", json={"queries": [other]}, headers=api.admin)
    assert r.status_code == 409 and "run1/pair7" in r.json()["detail"]


def test_judgement_cursor_sees_every_judgement_once(api):
    api.add_segments(12)
    api.add_queries(pairs(6, k=2))
    raters = [api.add_rater(f"c{i}") for i in range(2)]
    for h in raters:
        while (p := api.next_pair(h)) is not None:
            assert api.judge(h, p).status_code == 201
    seen, cursor = [], 0
    while True:
        page = api.client.get(f"{V}/judgements?after={cursor}&limit=5", headers=api.admin).json()
        if not page["judgements"]:
            assert page["next_cursor"] == cursor
            break
        seen += [j["id"] for j in page["judgements"]]
        cursor = page["next_cursor"]
    assert len(seen) == 12 and seen == sorted(set(seen))


def test_runs_jobs_and_status(api):
    c, admin = api.client, api.admin
    op = api.add_rater("op", "operator")
    job = c.post(f"{V}/jobs", json={"kind": "fapl", "config": {"seed": 1}}, headers=op)
    assert job.status_code == 201
    run = job.json()
    assert run["status"] == "queued" and run["config"] == {"seed": 1}
    assert [j["id"] for j in c.get(f"{V}/jobs?status=queued", headers=op).json()] == [run["id"]]

    claim = c.post(f"{V}/jobs/claim", json={"worker": "w1"}, headers=op).json()["job"]
    assert claim["id"] == run["id"] and claim["status"] == "running" and claim["worker"] == "w1"
    assert c.post(f"{V}/jobs/claim", json={"worker": "w2"}, headers=op).json() == {"job": None}

    api.add_segments(4, run_id=run["id"])
    qids = api.add_queries(pairs(2, run_id=run["id"]))
    h = api.add_rater("rx")
    api.judge(h, api.next_pair(h))
    st = c.get(f"{V}/runs/{run['id']}/status", headers=op).json()
    assert st["segments"] == 4 and st["queries"] == {"open": 1, "closed": 1, "cancelled": 0}
    assert st["judgements"] == 1 and st["last_judgement_id"] is not None

    filtered = c.get(f"{V}/judgements?run_id={run['id']}", headers=op).json()["judgements"]
    assert len(filtered) == 1 and filtered[0]["run_id"] == run["id"]

    # cancelling the job withdraws its open queries
    cancelled = c.post(f"{V}/jobs/{run['id']}/cancel", headers=op).json()
    assert cancelled["status"] == "cancelled" and cancelled["finished_at"]
    st = c.get(f"{V}/runs/{run['id']}/status", headers=op).json()
    assert st["queries"] == {"open": 0, "closed": 1, "cancelled": 1}
    assert api.next_pair(api.add_rater("late")) is None
    assert c.post(f"{V}/jobs/{run['id']}/cancel", headers=op).status_code == 200  # idempotent
    r = c.post(f"{V}/runs/{run['id']}/status", json={"status": "done"}, headers=op)
    assert r.status_code == 409 and "cancelled" in r.json()["detail"]

    # a second job runs to completion
    job2 = c.post(f"{V}/jobs", json={"kind": "apl"}, headers=admin).json()
    c.post(f"{V}/jobs/claim", json={"worker": "w3", "kind": "apl"}, headers=op)
    done = c.post(
        f"{V}/runs/{job2['id']}/status", json={"status": "done", "message": "ok"}, headers=op
    )
    assert done.status_code == 200 and done.json()["status"] == "done"
    assert c.post(f"{V}/jobs/{job2['id']}/cancel", headers=op).status_code == 409
    assert qids  # registered under the first run


def test_openapi_is_published(api):
    schema = api.client.get("/openapi.json").json()
    paths = schema["paths"]
    for path in (
        "/me",
        "/pairs/next",
        "/judgements",
        "/me/progress",
        "/segments",
        "/queries",
        "/runs/{run_id}/status",
        "/jobs",
        "/jobs/{job_id}/cancel",
        "/raters",
        "/raters/{rater_id}/disable",
    ):
        assert V + path in paths, path
    assert schema["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"
    assert api.client.get("/healthz").json() == {"status": "ok"}


# -- replay data from the segment store -----------------------------------------------------


def test_replay_streams_the_stored_records(make_api, tmp_path):
    import numpy as np

    from server.store import SegmentStore
    from server.store.synthetic import random_segment

    store = SegmentStore(tmp_path / "store", create=True)
    seg = random_segment(np.random.default_rng(7), length=12, n_humans=3, episode=2)
    path = store.write_segments([seg])
    api = make_api(gold_rate=0.0, store_dir=tmp_path / "store")
    meta = seg.meta
    body = {
        "segments": [
            {
                "id": meta.segment_id,
                "episode": meta.episode,
                "source": meta.source,
                "start_step": meta.start_step,
                "length": meta.length,
                "store_file": path.name,
            },
            {
                "id": "registered-not-stored",
                "episode": 0,
                "source": "policy",
                "start_step": 0,
                "length": 3,
                "store_file": "gone.mcap",
            },
        ]
    }
    assert api.client.post(f"{V}/segments", json=body, headers=api.admin).status_code == 200
    api.add_queries([{"segment_a": meta.segment_id, "segment_b": "registered-not-stored"}])
    h = api.add_rater("viewer")
    pair = api.next_pair(h)
    url = pair["segment_a"]["replay_url"]
    r = api.client.get(url, headers=h)
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-ndjson"
    lines = [json.loads(line) for line in r.text.splitlines()]
    # A rater gets the rater view: what the replay draws, never a reward or score.
    assert lines == [rec.rater_view().to_json() for rec in seg.records]
    assert r.headers["x-segment-view"] == "rater"
    assert "reward" not in r.text and "min_distance" not in r.text and "action" not in r.text
    assert int(r.headers["x-segment-length"]) == 12 == pair["segment_a"]["length"]
    assert api.client.get(url + "?view=rater", headers=h).text == r.text
    refused = api.client.get(url + "?view=full", headers=h)
    assert refused.status_code == 403 and "operator" in refused.json()["detail"]
    # Operators and admins (the trainer) still read the whole record, by default.
    full = api.client.get(url, headers=api.admin)
    assert full.headers["x-segment-view"] == "full"
    assert [json.loads(x) for x in full.text.splitlines()] == [rec.to_json() for rec in seg.records]
    op = api.add_rater("op", role="operator")
    as_rater = api.client.get(url + "?view=rater", headers=op)
    assert as_rater.text == r.text
    assert api.client.get(url + "?view=everything", headers=op).status_code == 422

    missing = api.client.get(pair["segment_b"]["replay_url"], headers=h)
    assert missing.status_code == 404 and "registered-not-stored" in missing.json()["detail"]
    unknown = api.client.get(f"{V}/segments/never-registered/records", headers=h)
    assert unknown.status_code == 404 and "not registered" in unknown.json()["detail"]
    assert api.client.get(url).status_code == 401


def test_a_segment_id_with_slashes_replays_through_its_replay_url(make_api, tmp_path):
    # The store allows "/" in ids (run-3/ep12/40+25); the replay URL quotes it as %2F,
    # which the server decodes before routing.
    import numpy as np

    from server.store import SegmentStore
    from server.store.synthetic import random_segment

    store = SegmentStore(tmp_path / "store", create=True)
    rng = np.random.default_rng(3)
    segs = [
        random_segment(rng, length=4, n_humans=2, segment_id=f"run-3/ep{e}/0+4") for e in (1, 2)
    ]
    path = store.write_segments(segs)
    api = make_api(gold_rate=0.0, store_dir=tmp_path / "store")
    rows = [
        {
            "id": s.meta.segment_id,
            "episode": 0,
            "source": "policy",
            "start_step": 0,
            "length": 4,
            "store_file": path.name,
        }
        for s in segs
    ]
    assert (
        api.client.post(f"{V}/segments", json={"segments": rows}, headers=api.admin).status_code
        == 200
    )
    api.add_queries([{"segment_a": segs[0].meta.segment_id, "segment_b": segs[1].meta.segment_id}])
    h = api.add_rater("slashes")
    pair = api.next_pair(h)
    for side in ("segment_a", "segment_b"):
        url = pair[side]["replay_url"]
        assert "%2F" in url
        r = api.client.get(url, headers=h)
        assert r.status_code == 200, r.text
        seg = next(s for s in segs if s.meta.segment_id == pair[side]["id"])
        assert [json.loads(x) for x in r.text.splitlines()] == [
            rec.rater_view().to_json() for rec in seg.records
        ]
    assert api.client.get(f"{V}/segments/run-3/ep9/0+4/records", headers=h).status_code == 404


def test_replay_without_a_store_directory_is_503(make_api, tmp_path):
    api = make_api(store_dir=tmp_path / "no-store-here")
    api.add_segments(1)
    r = api.client.get(f"{V}/segments/seg-0/records", headers=api.admin)
    assert r.status_code == 503 and "segment store is not available" in r.json()["detail"]
    assert "no-store-here" not in r.text and str(tmp_path) not in r.text  # no server paths


def test_every_setting_is_documented():
    import dataclasses
    from pathlib import Path

    from server.settings import Settings

    doc = (Path(__file__).resolve().parents[2] / "docs" / "server.md").read_text()
    for f in dataclasses.fields(Settings):
        assert f"`{f.metadata['env']}`" in doc and f"`{f.metadata['flag']}`" in doc, f.name
