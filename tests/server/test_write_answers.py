"""A route that writes answers from inside its write: if the answer cannot be built, nothing is
committed (SQLite and PostgreSQL).

The probe's case: a job whose config could not be serialised was committed (with its audit
row) and answered 500; the claim route then committed ``status=running`` for a worker that
only ever saw a 500. Here the answer's serialisation is made to fail on *every* route that
writes, and each must answer 500 with every table unchanged, then succeed (and write) once
serialisation works again.
"""

from __future__ import annotations

from fastapi.routing import APIRoute
from fastapi.testclient import TestClient

from server.api import respond
from server.api.app import ROUTERS

V = "/api/v1"


class Forced(RuntimeError):
    pass


def _fail(*_args, **_kwargs):
    raise Forced("serialisation made to fail by the test")


def _write_routes() -> set[tuple[str, str]]:
    return {
        (method, V + route.path)
        for router in ROUTERS
        for route in router.routes
        if isinstance(route, APIRoute)
        for method in route.methods
        if method != "GET"
    }


def test_every_write_route_rolls_back_when_its_answer_fails(api, snapshot, monkeypatch):
    api.add_segments(8)
    q1, q2, q3 = api.add_queries(
        [{"segment_a": f"seg-{2 * i}", "segment_b": f"seg-{2 * i + 1}"} for i in range(3)]
    )
    ann, bob = api.add_rater("ann"), api.add_rater("bob")
    op = api.add_rater("op", "operator")
    bob_id = api.client.get(f"{V}/me", headers=bob).json()["id"]
    job = api.client.post(f"{V}/jobs", json={"kind": "fapl"}, headers=op).json()["id"]
    # A client that turns a server error into a 500 answer instead of raising it here.
    client = TestClient(api.client.app, raise_server_exceptions=False)

    def judgement() -> dict:
        pair = api.client.post(f"{V}/pairs/next", headers=ann).json()["pair"]
        return {
            "query_id": pair["query_id"],
            "label": 1,
            "display_order": pair["display_order"],
            "time_to_decide_ms": 40,
        }

    seg = {"episode": 0, "source": "policy", "start_step": 0, "length": 3, "store_file": "x"}
    # A tele-op episode (synthetic steps) for POST /demonstrations, which writes the store.
    import numpy as np

    from server.store.synthetic import random_records

    api.client.app.state.fapl.settings.store_dir.mkdir(parents=True, exist_ok=True)
    steps = [r.to_json() for r in random_records(np.random.default_rng(0), 4, 2)]
    point = {"step": 0, "name": "success_rate", "value": 0.5}
    # (method, route, concrete path, headers, body or a function making it): each writes.
    cases = [
        ("POST", "/pairs/next", "/pairs/next", bob, None),
        ("POST", "/pairs/{query_id}/release", "/pairs/{lease}/release", bob, None),
        ("POST", "/judgements", "/judgements", ann, judgement),
        ("POST", "/segments", "/segments", op, {"segments": [{"id": "new", **seg}]}),
        ("POST", "/queries", "/queries", op, {"queries": [{"segment_a": "new", "segment_b": "seg-0"}]}),
        ("POST", "/queries/{query_id}/cancel", f"/queries/{q3}/cancel", op, None),
        ("POST", "/jobs", "/jobs", op, {"kind": "apl", "config": {"seed": 1}}),
        ("POST", "/jobs/claim", "/jobs/claim", op, {"worker": "w1"}),
        ("POST", "/jobs/{job_id}/heartbeat", f"/jobs/{job}/heartbeat", op, {"worker": "w1", "attempt": 1, "progress": 0.5}),
        ("POST", "/runs/{run_id}/status", f"/runs/{job}/status", op, {"status": "running", "message": "x"}),
        ("POST", "/runs/{run_id}/metrics", f"/runs/{job}/metrics", op, {"points": [point]}),
        ("POST", "/demonstrations", "/demonstrations", ann, {"steps": steps}),
        ("POST", "/jobs/{job_id}/cancel", f"/jobs/{job}/cancel", op, None),
        ("POST", "/raters", "/raters", api.admin, {"name": "carol"}),
        ("POST", "/raters/{rater_id}/disable", f"/raters/{bob_id}/disable", api.admin, None),
    ]  # fmt: skip
    assert {(m, V + route) for m, route, *_ in cases} == _write_routes(), (
        "a write route is untested"
    )

    lease = None
    for method, route, path, headers, body in cases:
        if "{lease}" in path:
            path = path.format(lease=lease)
        payload = body() if callable(body) else body
        before = snapshot(api.database)
        with monkeypatch.context() as m:
            m.setattr(respond, "encode", _fail)
            r = client.request(method, V + path, json=payload, headers=headers)
        assert r.status_code == 500, (route, r.status_code, r.text)
        assert r.json() == {"detail": "internal server error (logged)", "code": "internal"}
        assert snapshot(api.database) == before, f"{route} committed although its answer failed"

        r = client.request(method, V + path, json=payload, headers=headers)
        assert r.status_code in (200, 201), (route, r.text)
        assert snapshot(api.database) != before, f"{route} wrote nothing: the case proves nothing"
        if route == "/pairs/next":
            lease = r.json()["pair"]["query_id"]
        if route == "/jobs/claim":
            # The worker that got the 500 never owned the job: this claim got it, running.
            claimed = r.json()["job"]
            assert claimed["id"] == job and claimed["status"] == "running"
            assert claimed["worker"] == "w1" and claimed["attempt"] == 1
    assert q1 and q2  # registered for the lease and judgement cases
