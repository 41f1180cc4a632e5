"""server/client.py against a real API server: typed answers, errors, retries that never
store an answer twice; and the label mapping from display order to DB order."""

from __future__ import annotations

import httpx
import pytest
from hypothesis import given
from hypothesis import strategies as st
from webfixtures import *  # noqa: F403  (the fixtures: see webfixtures.py)

from server.client import (
    ApiClient,
    ApiUnreachable,
    Conflict,
    Forbidden,
    Unauthorized,
    ago,
    label_for,
)


@given(st.sampled_from(["left", "right", "equal"]), st.sampled_from(["AB", "BA"]))
def test_a_choice_maps_back_to_db_order(choice, order):
    pref = label_for(choice, order)
    # Whatever the display order, the segment the rater preferred is the one stored better.
    flipped = label_for(choice, "BA" if order == "AB" else "AB")
    assert pref + flipped == 1.0
    if choice == "equal":
        assert pref == 0.5
    a_shown_left = order == "AB"
    assert pref == {
        ("left", True): 1.0,
        ("left", False): 0.0,
        ("right", True): 0.0,
        ("right", False): 1.0,
    }.get((choice, a_shown_left), 0.5)
    with pytest.raises(ValueError, match="display_order"):
        label_for(choice, "LR")


def test_ago_says_an_age_in_its_largest_whole_unit():
    from datetime import UTC, datetime, timedelta

    now = datetime(2026, 1, 1, 12, 0, tzinfo=UTC)
    for seconds, text in [
        (0, "0 s ago"),
        (59.9, "59 s ago"),
        (60, "1 min ago"),
        (3599, "59 min ago"),
        (3600, "1 h ago"),
        (86_399, "23 h ago"),
        (2 * 86_400 + 5, "2 d ago"),
        (-3, "0 s ago"),  # a clock a little ahead of this one
    ]:
        assert ago(now - timedelta(seconds=seconds), now) == text, seconds
    assert ago(None, now) == "—"


class DropAfterSending(httpx.BaseTransport):
    """Forwards each request, then loses the first ``drops`` answers to POST /judgements
    (the judgement reached the database; the client never heard back)."""

    def __init__(self, drops: int) -> None:
        self.inner = httpx.HTTPTransport()
        self.drops = drops
        self.sent = 0

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        response = self.inner.handle_request(request)
        if request.url.path.endswith("/judgements") and request.method == "POST":
            self.sent += 1
            if self.drops > 0:
                self.drops -= 1
                response.read()
                raise httpx.ReadError("connection reset after the request was sent")
        return response


def test_a_lost_answer_is_retried_and_stored_once(service, seed_pairs, add_rater):
    seed_pairs(2)
    token = add_rater("hana")
    transport = DropAfterSending(drops=2)
    waits = []
    api = ApiClient(service.url, token, transport=transport, sleep=waits.append)
    pair = api.next_pair()
    j = api.judge(pair, "left", 900, retries=3, backoff=0.01)
    assert transport.sent == 3 and waits == [0.01, 0.02]
    assert j.created is False  # the first attempt had stored it; the retry found it
    assert j.preference == label_for("left", pair.display_order)
    rows, _ = service.client().judgements()
    assert [(r["query_id"], r["preference"]) for r in rows] == [(pair.query_id, j.preference)]
    # Out of retries: the caller hears that nothing is known to be stored.
    api2 = ApiClient(service.url, token, transport=DropAfterSending(drops=5), sleep=lambda s: None)
    second = api2.next_pair()
    with pytest.raises(ApiUnreachable):
        api2.judge(second, "right", retries=1)


def test_typed_errors(service, seed_pairs, add_rater):
    seed_pairs(1)
    rater = ApiClient(service.url, add_rater("ivan"))
    pair = rater.next_pair()
    assert pair.shown() == (
        (pair.segment_a, pair.segment_b)
        if pair.display_order == "AB"
        else (pair.segment_b, pair.segment_a)
    )
    steps = rater.segment_steps(pair.segment_a.id)
    assert len(steps) == pair.segment_a.length
    with pytest.raises(Forbidden, match="operator"):
        rater.segment_records(pair.segment_a.id)
    assert len(service.client().segment_records(pair.segment_a.id)) == pair.segment_a.length
    rater.judge(pair, "equal")
    with pytest.raises(Conflict):
        rater.judge(pair, "left")  # a changed label for the same pair
    with pytest.raises(Unauthorized):
        ApiClient(service.url, "fapl_not-a-token").me()
    with pytest.raises(ApiUnreachable):
        ApiClient("http://127.0.0.1:9", None, timeout=0.5).health()


def test_healthz_reports_the_api_and_the_ui(service, ui):
    from fastapi.testclient import TestClient

    from server.api import create_app
    from server.settings import Settings

    def health(ui_url):
        settings = Settings.from_env({}, db_url="sqlite://", ui_url=ui_url)
        with TestClient(create_app(settings, db=service.db)) as client:
            return client.get("/healthz").json()

    assert health(ui.url) == {"status": "ok", "ui": {"url": ui.url, "status": "ok"}}
    gone = health("http://127.0.0.1:9")
    assert gone["status"] == "ok" and gone["ui"]["status"] == "unreachable"
    # And the UI reports the API as it sees it.
    assert ui.health()["api"] == {"status": "ok"}
