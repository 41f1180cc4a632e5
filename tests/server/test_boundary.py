"""The API's boundary on SQLite and PostgreSQL: free-form JSON fields, the body parser, strict
ids, errors without server paths. Every refusal is checked to have written nothing (every
table compared before and after), and after every accepted write every read route must
still answer (``read_everything``)."""

from __future__ import annotations

import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from server.json_fields import MAX_BYTES, MAX_DEPTH

V = "/api/v1"


@pytest.fixture
def store_api(make_api, tmp_path):
    """An Api whose segment store directory exists (empty), gold rate 0."""
    (tmp_path / "store").mkdir(exist_ok=True)
    return make_api(gold_rate=0.0, store_dir=tmp_path / "store")


def nested(depth: int) -> dict:
    """An object nested ``depth`` levels deep (the outer object is level 1)."""
    value: dict = {}
    for _ in range(depth - 1):
        value = {"a": value}
    return value


def segment(i: int, **extra) -> dict:
    return {
        "id": f"b{i}",
        "episode": 0,
        "source": "policy",
        "start_step": 0,
        "length": 5,
        "store_file": "b.mcap",
        **extra,
    }


def post_raw(api, path: str, body: bytes, headers: dict | None = None, **kw):
    h = {**api.admin, "content-type": "application/json"} if headers is None else headers
    return api.client.post(path, content=body, headers=h, **kw)


# -- free-form JSON fields: one rule --------------------------------------------------------


def _job(config) -> dict:
    return {"kind": "fapl", "config": config}


def _segments(stats) -> dict:
    return {"segments": [segment(0, stats=stats)]}


FIELDS = [("/jobs", _job, "config"), ("/segments", _segments, "stats")]

REFUSED_JSON = [
    # (what, value, status, the detail names)
    ("300 levels deep", nested(300), 422, [f"limit is {MAX_DEPTH}"]),
    (f"{MAX_DEPTH + 1} levels deep", nested(MAX_DEPTH + 1), 422, [f"limit is {MAX_DEPTH}"]),
    ("a list 40 levels deep", {"x": json.loads("[" * 40 + "]" * 40)}, 422, ["32"]),
    ("too large", {"blob": "x" * MAX_BYTES}, 422, [f"the limit is {MAX_BYTES} bytes"]),
    ("a float beyond 2**53", {"x": [2.781719971353679e16]}, 422, ["2**53", "x[0]"]),
    ("a NUL in a value", {"k": "a\x00b"}, 422, ["NUL"]),
    ("a NUL in a key", {"a\x00": 1}, 422, ["NUL", "key"]),
    ("not an object", [1, 2], 422, ["dict"]),
]


@pytest.mark.parametrize("path, body, field", FIELDS, ids=["jobs.config", "segments.stats"])
def test_free_form_fields_are_bounded_and_refusals_write_nothing(
    store_api, snapshot, path, body, field
):
    api = store_api
    before = snapshot(api.database)
    for what, value, status, says in REFUSED_JSON:
        r = api.client.post(f"{V}{path}", json=body(value), headers=api.admin)
        assert r.status_code == status, (what, r.text)
        text = json.dumps(r.json()["detail"])
        assert field in text, (what, text)
        for word in says:
            assert word in text, (what, word, text)
        assert snapshot(api.database) == before, what


NOT_JSON_NUMBERS = [
    ("NaN", b"NaN", "NaN"),
    ("Infinity", b"Infinity", "Infinity"),
    ("-Infinity", b"-Infinity", "-Infinity"),
    ("1e400", b"1e400", "too large"),
    ("-1e400", b"-1e400", "too large"),
    ("a 5000-digit integer", b"9" * 5000, "5000 digits"),
    ("beyond 64 bits", str(2**64).encode(), "too large"),
]


@pytest.mark.parametrize("path, body, field", FIELDS, ids=["jobs.config", "segments.stats"])
def test_non_finite_numbers_are_refused_on_both_backends(store_api, snapshot, path, body, field):
    """PostgreSQL answered 500 for these, SQLite stored the non-standard text NaN."""
    api = store_api
    before = snapshot(api.database)
    for what, number, says in NOT_JSON_NUMBERS:
        raw = json.dumps(body({"x": {"y": [0, "NUMBER"]}})).replace('"NUMBER"', number.decode())
        r = post_raw(api, f"{V}{path}", raw.encode())
        assert r.status_code == 400, (what, r.text)
        assert says in r.json()["detail"], (what, r.json())
        assert snapshot(api.database) == before, what


@pytest.mark.parametrize("path, body, field", FIELDS, ids=["jobs.config", "segments.stats"])
def test_what_is_accepted_is_readable_through_every_route(
    store_api, read_everything, path, body, field
):
    api = store_api
    accepted = [
        nested(MAX_DEPTH),
        {"blob": "x" * (MAX_BYTES - 100)},
        {"big": 2**63 - 1, "small": -(2**63), "tiny": 5e-324, "huge": -9.0e15, "e": 1.5e-300},
        {"text": "naïve ✓ 🙂 \u2028", "🙂": None, "": [True, False, {}]},
    ]
    for i, value in enumerate(accepted):
        payload = body(value)
        if path == "/segments":
            payload["segments"][0]["id"] = f"accepted-{i}"
        r = api.client.post(f"{V}{path}", json=payload, headers=api.admin)
        assert r.status_code in (200, 201), r.text
        if path == "/jobs":
            assert r.json()["config"] == value  # the answer holds what was stored
            stored = api.client.get(f"{V}/jobs/{r.json()['id']}", headers=api.admin).json()
            assert stored["config"] == value
        assert read_everything(api) > 10


JSON_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**70), max_value=2**70)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=8),
    lambda children: (
        st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=4), children, max_size=3)
    ),
    max_leaves=12,
)


@given(config=st.dictionaries(st.text(max_size=4), JSON_VALUES, max_size=4))
@settings(
    max_examples=25,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=list(HealthCheck),
)
def test_a_job_config_is_either_refused_with_nothing_written_or_readable_everywhere(
    store_api, snapshot, read_everything, config
):
    api = store_api
    before = snapshot(api.database)
    raw = json.dumps({"kind": "fapl", "config": config}, allow_nan=True).encode()
    r = post_raw(api, f"{V}/jobs", raw)
    assert r.status_code in (201, 400, 422), r.text
    if r.status_code == 201:
        read_everything(api)
        claimed = api.client.post(f"{V}/jobs/claim", json={"worker": "w"}, headers=api.admin)
        assert claimed.status_code == 200 and claimed.json()["job"]["config"] == config
    else:
        assert snapshot(api.database) == before


def test_the_domain_functions_apply_the_same_rule(database, snapshot):
    """The CLI and the trainer write through jobs/registry directly: refused there too."""
    from datetime import UTC, datetime

    from server import auth, jobs, registry
    from server.errors import InvalidInput

    with database.write() as s:
        admin = auth.create_rater(s, "root", "admin", via="test")[0].id
    before = snapshot(database)
    now = datetime(2026, 1, 1, tzinfo=UTC)
    bad = [nested(MAX_DEPTH + 1), {"x": float("nan")}, {"x": float("inf")}, {"x": 2**64}]
    for value in bad:
        with pytest.raises(InvalidInput, match="config"), database.write() as s:
            jobs.create_job(s, "fapl", value, actor_id=admin, now=now)
        spec = registry.SegmentSpec(
            id="s", episode=0, source="policy", start_step=0, length=1, store_file="f",
            stats=value,
        )  # fmt: skip
        with pytest.raises(InvalidInput, match=r"segments\[0\]\.stats"), database.write() as s:
            registry.register_segments(s, [spec], actor_id=admin, now=now)
    assert snapshot(database) == before


# -- the body parser: says what was wrong; authentication first -----------------------------


BAD_BODIES = [
    # (what, body, headers beyond the token, status, the detail says)
    ("not UTF-8", b'{"kind": "\xff\xfe"}', {"content-type": "application/json"}, 400, "UTF-8"),
    ("latin-1 text", '{"kind": "é"}'.encode("latin-1"), {"content-type": "application/json"}, 400,
     "offset 10"),
    ("a byte-order mark", b'\xef\xbb\xbf{"kind": "x"}', {"content-type": "application/json"},
     400, "BOM"),
    ("a 5,000-digit number", b'{"kind": "x", "config": {"n": ' + b"7" * 5000 + b"}}",
     {"content-type": "application/json"}, 400, "5000 digits"),
    ("100,000 levels deep", b"[" * 100_000 + b"]" * 100_000, {"content-type": "application/json"},
     400, "nested too deeply"),
    ("an unpaired surrogate", b'{"kind": "\\ud800x"}', {"content-type": "application/json"}, 400,
     "surrogate"),
    ("a syntax error", b'{"kind": "x",}', {"content-type": "application/json"}, 400,
     "not valid JSON"),
    ("JSON as text/plain", b'{"kind": "x"}', {"content-type": "text/plain"}, 415, "text/plain"),
    ("JSON as a form", b'{"kind": "x"}', {"content-type": "application/x-www-form-urlencoded"},
     415, "x-www-form-urlencoded"),
    ("no content type", b'{"kind": "x"}', {}, 415, "no Content-Type"),
    ("JSON in latin-1", b'{"kind": "x"}', {"content-type": "application/json; charset=latin-1"},
     415, "UTF-8"),
]  # fmt: skip


def test_the_parser_names_the_problem_and_writes_nothing(store_api, snapshot):
    api = store_api
    before = snapshot(api.database)
    for what, body, headers, status, says in BAD_BODIES:
        r = post_raw(api, f"{V}/jobs", body, headers={**api.admin, **headers})
        assert r.status_code == status, (what, r.text[:300])
        assert says in r.json()["detail"], (what, r.json())
        assert r.json()["code"] in ("bad_request", "unsupported_media_type")
        assert snapshot(api.database) == before, what
    # The same parser on a rater's hot route.
    h = api.add_rater("parser")
    before = snapshot(api.database)
    deep_label = b'{"query_id": 1, "label": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    r = post_raw(api, f"{V}/judgements", deep_label, {**h, "content-type": "application/json"})
    assert r.status_code == 400 and "nested too deeply" in r.json()["detail"]
    r = post_raw(api, f"{V}/judgements", b'{"label": 1}', {**h, "content-type": "text/plain"})
    assert r.status_code == 415
    assert snapshot(api.database) == before


def test_authentication_comes_before_the_body(store_api, snapshot):
    """Without a valid token, a malformed body is a 401 (a rater on an operator route: 403),
    not a 400/415/422 that would tell an anonymous caller about the route."""
    api = store_api
    rater = api.add_rater("nosy")
    before = snapshot(api.database)
    malformed = [
        (b'{"kind": ', {"content-type": "application/json"}),
        (b'{"kind": "x"}', {"content-type": "text/plain"}),
        (b"\xff", {"content-type": "application/json"}),
        (b'{"kind": 5}', {"content-type": "application/json"}),  # schema-invalid
        (b"NaN", {}),
    ]
    for body, headers in malformed:
        for auth, status in (
            ({}, 401),
            ({"Authorization": "Bearer fapl_nope"}, 401),
            ({"Authorization": "Basic abc"}, 401),
            (rater, 403),
        ):
            r = post_raw(api, f"{V}/jobs", body, headers={**headers, **auth})
            assert r.status_code == status, (body, auth, r.text)
            assert r.json()["code"] in ("unauthenticated", "forbidden")
    assert snapshot(api.database) == before


# -- strict ids -----------------------------------------------------------------------------


def test_a_boolean_or_a_float_is_no_id(store_api, snapshot):
    """`"query_id": true` was read as 1 and a judgement stored for the leased query 1."""
    api = store_api
    api.add_segments(4)
    api.add_queries(
        [{"segment_a": "seg-0", "segment_b": "seg-1"}, {"segment_a": "seg-2", "segment_b": "seg-3"}]
    )
    h = api.add_rater("strict")
    pair = api.next_pair(h)
    assert pair["query_id"] == 1  # the case of the report: query 1 is leased
    before = snapshot(api.database)
    body = {"label": 1, "display_order": pair["display_order"], "time_to_decide_ms": 5}
    for bad in (True, 1.0, "1", [1], None):
        r = api.client.post(f"{V}/judgements", json={**body, "query_id": bad}, headers=h)
        assert r.status_code == 422 and "query_id" in json.dumps(r.json()["detail"]), bad
    for field, bad in (("time_to_decide_ms", 5.0), ("time_to_decide_ms", True)):
        r = api.client.post(f"{V}/judgements", json={**body, "query_id": 1, field: bad}, headers=h)
        assert r.status_code == 422 and field in json.dumps(r.json()["detail"]), (field, bad)
    queries = [
        ("run_id", True),
        ("run_id", 1.0),
        ("required_judgements", 2.0),
        ("required_judgements", True),
        ("is_gold", 1),
        ("is_gold", "true"),
        ("gold_preference", True),
        ("priority", True),
        ("priority", "0.5"),
    ]
    for field, bad in queries:
        q = {"segment_a": "seg-0", "segment_b": "seg-2", field: bad}
        r = api.client.post(f"{V}/queries", json={"queries": [q]}, headers=api.admin)
        assert r.status_code == 422 and field in json.dumps(r.json()["detail"]), (field, bad)
    for field, bad in (("episode", False), ("length", 5.0), ("start_step", "0"), ("run_id", True)):
        r = api.client.post(
            f"{V}/segments", json={"segments": [segment(9, **{field: bad})]}, headers=api.admin
        )
        assert r.status_code == 422 and field in json.dumps(r.json()["detail"]), (field, bad)
    for path in ("1.0", "true", "+1", "%201", "1e0", "0x1", "-1"):
        r = api.client.post(f"{V}/pairs/{path}/release", headers=h)
        assert r.status_code == 422, (path, r.text)
        r = api.client.get(f"{V}/jobs/{path}", headers=api.admin)
        assert r.status_code == 422, (path, r.text)
    for query in ("after=1.0", "after=true", "limit=5.0", "run_id=+1", "after=%201"):
        r = api.client.get(f"{V}/judgements?{query}", headers=api.admin)
        assert r.status_code == 422, (query, r.text)
    assert snapshot(api.database) == before
    # The valid submission still works.
    assert api.judge(h, pair).status_code == 201


# -- no server paths in errors --------------------------------------------------------------


def test_errors_name_no_server_path(make_api, tmp_path, snapshot):
    import numpy as np

    from server.store import SegmentStore
    from server.store.synthetic import random_segment

    store = SegmentStore(tmp_path / "store", create=True)
    seg = random_segment(np.random.default_rng(3), length=6, n_humans=2)
    store.write_segments([seg])
    api = make_api(gold_rate=0.0, store_dir=tmp_path / "store")
    api.client.post(
        f"{V}/segments",
        json={"segments": [segment(0, id="registered-not-stored")]},
        headers=api.admin,
    )
    h = api.add_rater("viewer")
    r = api.client.get(f"{V}/segments/registered-not-stored/records", headers=h)
    assert r.status_code == 404 and "registered-not-stored" in r.json()["detail"]
    assert str(tmp_path) not in r.text and "store'" not in r.text

    gone = make_api(store_dir=tmp_path / "missing-store")
    r = gone.client.get(f"{V}/segments/registered-not-stored/records", headers=gone.admin)
    assert r.status_code == 503 and str(tmp_path) not in r.text
    r = gone.client.get(f"{V}/admin/export?table=judgements&format=jsonl", headers=gone.admin)
    assert r.status_code == 503 and str(tmp_path) not in r.text
