"""POST /demonstrations: a tele-op episode becomes expert segments the trainer loads."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from server.db.models import Segment as SegmentRow

V = "/api/v1"


@pytest.fixture(scope="module")
def demo():
    from trainer.expert import generate_demonstrations

    return generate_demonstrations(1, humans=3, seed=11)[0]


def test_an_uploaded_episode_is_stored_as_expert_experience(make_api, tmp_path, demo, snapshot):
    from trainer.demos import load_demonstrations

    api = make_api(gold_rate=0.0, store_dir=tmp_path / "store")
    (tmp_path / "store").mkdir()
    h = api.add_rater("driver")
    body = {k: v for k, v in demo.to_json().items() if k in ("steps", "final", "preset")}
    r = api.client.post(f"{V}/demonstrations", json=body, headers=h)
    assert r.status_code == 201, r.text
    out = r.json()
    assert out["created"] and out["steps"] == len(demo) and out["outcome"] == demo.outcome
    (loaded,) = load_demonstrations(tmp_path / "store")
    assert loaded.steps == demo.steps and loaded.final == demo.final
    assert loaded.who == "driver" and loaded.run == out["run"] and loaded.source == "expert"
    with api.database.read() as session:
        rows = session.scalars(select(SegmentRow).where(SegmentRow.id.in_(out["segments"])))
        assert {row.source for row in rows} == {"expert"}
    # A retried upload stores nothing new.
    before = snapshot(api.database)
    again = api.client.post(f"{V}/demonstrations", json=body, headers=h)
    assert again.status_code == 200 and again.json()["created"] is False
    assert again.json()["segments"] == out["segments"]
    assert snapshot(api.database) == before
    assert len(load_demonstrations(tmp_path / "store")) == 1


def test_a_malformed_episode_is_refused_and_nothing_is_written(make_api, tmp_path, demo, snapshot):
    api = make_api(gold_rate=0.0, store_dir=tmp_path / "store")
    (tmp_path / "store").mkdir()
    h = api.add_rater("driver")
    steps = [s for s in demo.to_json()["steps"]]
    gap = {"steps": [steps[0], steps[2]]}
    before = snapshot(api.database)
    r = api.client.post(f"{V}/demonstrations", json=gap, headers=h)
    assert r.status_code == 422 and "consecutive" in r.json()["detail"]
    bad = {"steps": [{**steps[0], "robot": {"position": [0, 0]}}]}
    r = api.client.post(f"{V}/demonstrations", json=bad, headers=h)
    assert r.status_code == 422 and "steps[0]" in r.json()["detail"]
    r = api.client.post(
        f"{V}/demonstrations", json={"steps": steps, "who": "someone else"}, headers=h
    )
    assert r.status_code == 422
    assert api.client.post(f"{V}/demonstrations", json={"steps": steps}).status_code == 401
    assert snapshot(api.database) == before
    assert not list((tmp_path / "store").glob("*.mcap"))


def test_learning_curve_points_are_reported_and_read_after_a_cursor(api, snapshot):
    from server.api.metrics import MetricsIn  # noqa: F401  (the route's own schema)

    op = api.add_rater("worker", role="operator")
    job = api.client.post(f"{V}/jobs", json={"kind": "fapl", "config": {}}, headers=op).json()
    url = f"{V}/runs/{job['id']}/metrics"
    pts = [{"step": s, "name": "success_rate", "value": s / 10} for s in range(3)]
    assert api.client.post(url, json={"points": pts}, headers=op).json() == {"added": 3}
    page = api.client.get(url, headers=op).json()
    assert [p["value"] for p in page["points"]] == [0.0, 0.1, 0.2]
    more = [{"step": 3, "name": "labels_used", "value": 40}]
    api.client.post(url, json={"points": more}, headers=op)
    after = api.client.get(url, params={"after": page["next_cursor"]}, headers=op).json()
    assert [(p["name"], p["value"]) for p in after["points"]] == [("labels_used", 40.0)]
    rater = api.add_rater("r")
    before = snapshot(api.database)
    bad = [{"step": 0, "name": "Bad Name", "value": 1.0}]
    assert api.client.post(url, json={"points": bad}, headers=op).status_code == 422
    assert (
        api.client.post(f"{V}/runs/999/metrics", json={"points": pts}, headers=op).status_code
        == 404
    )
    assert api.client.get(url, headers=rater).status_code == 403
    assert snapshot(api.database) == before


def test_upcoming_names_the_segments_of_the_next_pairs_without_leasing(api, snapshot):
    segs = api.add_segments(8)
    api.add_queries(
        [{"segment_a": segs[2 * i], "segment_b": segs[2 * i + 1], "priority": -i} for i in range(4)]
    )
    h = api.add_rater("ahead")
    first = api.next_pair(h)
    before = snapshot(api.database)
    up = api.client.get(f"{V}/pairs/upcoming", params={"limit": 2}, headers=h).json()
    assert snapshot(api.database) == before  # a hint: nothing leased
    held = {first["segment_a"]["id"], first["segment_b"]["id"]}
    assert not held & set(up["segments"]) and len(up["segments"]) == 4
    api.judge(h, first)
    nxt = api.next_pair(h)
    assert {nxt["segment_a"]["id"], nxt["segment_b"]["id"]} <= set(up["segments"])


def test_upcoming_names_first_the_pair_the_next_turn_leases(make_api, snapshot):
    # Gold rate 0.5: the turns alternate ordinary, gold, ordinary, gold ... so the pair
    # named first is of the kind the rater's next turn asks for, each time.
    api = make_api(gold_rate=0.5)
    segs = api.add_segments(12)
    api.add_queries(
        [
            {"segment_a": segs[2 * i], "segment_b": segs[2 * i + 1], "priority": -i}
            | ({"is_gold": True, "gold_preference": 1.0} if i % 2 else {})
            for i in range(6)
        ]
    )
    h = api.add_rater("guess")
    for _ in range(5):
        before = snapshot(api.database)
        up = api.client.get(f"{V}/pairs/upcoming", params={"limit": 2}, headers=h).json()
        assert snapshot(api.database) == before  # a hint: nothing leased
        first = up["pairs"][0]
        pair = api.next_pair(h)
        assert (pair["query_id"], pair["display_order"]) == (
            first["query_id"],
            first["display_order"],
        )
        assert (pair["segment_a"]["id"], pair["segment_b"]["id"]) == (
            first["segment_a"],
            first["segment_b"],
        )
        assert set(up["segments"]) == {
            s for p in up["pairs"] for s in (p["segment_a"], p["segment_b"])
        }
        assert api.judge(h, pair).status_code == 201
    assert (
        api.client.get(f"{V}/pairs/upcoming", headers=h).json()["pairs"][0]["query_id"]
        == (api.next_pair(h)["query_id"])
    )
