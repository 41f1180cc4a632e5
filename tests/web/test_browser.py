"""The labelling UI in a real browser (headless Chromium) against a real API and viser UI.

Each test opens invite links in fresh browser contexts and drives the page as a rater
would: by keyboard, with the page's own buttons, reloading it. What is stored is read back
from the API (the trainer's view: GET /judgements) and the segment store.
"""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import numpy as np
import pytest
from webfixtures import *  # noqa: F403  (the fixtures: see webfixtures.py)

from server.client import label_for
from web.labelling import MIN_WATCH_SECONDS

PAIR_RE = r"Pair (\d+) —"
KEYS = {"left": "1", "right": "2", "equal": "3"}


def body(page) -> str:
    return page.inner_text("body")


def wait_pair(page, not_id: int | None = None, timeout: float = 15) -> int:
    """The id of the pair the page shows, once it shows one other than ``not_id``."""
    page.wait_for_function(
        """([re, notId]) => {
            const m = new RegExp(re).exec(document.body.innerText);
            return m !== null && Number(m[1]) !== notId;
        }""",
        arg=[PAIR_RE, -1 if not_id is None else not_id],
        timeout=timeout * 1000,
    )
    return int(re.search(PAIR_RE, body(page)).group(1))


def wait_pair_or_none(page, not_id: int | None, timeout: float = 30) -> int | None:
    """The next pair's id, or None once the page says no pair waits."""
    page.wait_for_function(
        """([re, notId]) => {
            const text = document.body.innerText;
            const m = new RegExp(re).exec(text);
            return text.includes("No pairs right now") || (m !== null && Number(m[1]) !== notId);
        }""",
        arg=[PAIR_RE, -1 if not_id is None else not_id],
        timeout=timeout * 1000,
    )
    m = re.search(PAIR_RE, body(page))
    return None if m is None or int(m.group(1)) == not_id else int(m.group(1))


def wait_text(page, text: str, timeout: float = 30) -> None:
    page.wait_for_function(
        "t => document.body.innerText.includes(t)", arg=text, timeout=timeout * 1000
    )


def lease_of(rater, query_id: int, timeout: float = 10):
    """The pair ``rater`` holds, once it is ``query_id``: the page shows the likeliest next
    pair the moment an answer is given, and leases it once the answer is stored."""
    deadline = time.monotonic() + timeout
    while True:
        current = rater.progress().current
        if (current is not None and current.query_id == query_id) or time.monotonic() > deadline:
            return current
        time.sleep(0.05)


def stored(service) -> dict[int, list[dict]]:
    """query id -> the judgements stored for it (read as the trainer reads them)."""
    rows, _ = service.client().judgements()
    out: dict[int, list[dict]] = {}
    for r in rows:
        out.setdefault(r["query_id"], []).append(r)
    return out


def answer(page, choice: str) -> None:
    time.sleep(MIN_WATCH_SECONDS + 0.05)  # a person watches before answering
    page.keyboard.press(KEYS[choice])


def test_a_rater_labels_ten_pairs_by_keyboard_alone(service, ui, pages, seed_pairs, add_rater):
    seed_pairs(12)
    token = add_rater("alice")
    rater = service.client(token)
    page = pages.open(token)
    expected: dict[int, float] = {}
    choices = ["left", "right", "equal", "right", "left", "left", "equal", "right", "left", "right"]
    shown = None
    for choice in choices:
        shown = wait_pair(page, not_id=shown)
        lease = lease_of(rater, shown)
        assert lease is not None and lease.query_id == shown
        expected[shown] = label_for(choice, lease.display_order)
        answer(page, choice)
    wait_text(page, "10 labelled this session")
    got = stored(service)
    assert {q: [j["preference"] for j in js] for q, js in got.items()} == {
        q: [p] for q, p in expected.items()
    }
    orders = {js[0]["display_order"] for js in got.values()}
    assert orders <= {"AB", "BA"}
    assert "Stored ✓" in body(page)
    # The token left the address bar once it was in the page's storage.
    assert "token" not in page.url


@pytest.mark.parametrize(
    "service_db_url",
    ["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)],
    indirect=True,
)
def test_two_raters_at_once_never_exceed_k_nor_see_a_pair_twice(
    service, ui, pages, seed_pairs, add_rater
):
    ids = seed_pairs(3, k=2) + seed_pairs(3, k=1, seed=1)
    k = {q: 2 for q in ids[:3]} | {q: 1 for q in ids[3:]}
    pa, pb = pages.open(add_rater("ann")), pages.open(add_rater("bob"))
    seen = {"ann": [], "bob": []}
    last = {"ann": None, "bob": None}
    done = set()
    for _ in range(20):
        for name, page in (("ann", pa), ("bob", pb)):
            if name in done:
                continue
            q = wait_pair_or_none(page, not_id=last[name])
            if q is None:
                done.add(name)
                continue
            seen[name].append(q)
            last[name] = q
            answer(page, "left" if len(seen[name]) % 2 else "equal")
        if done == {"ann", "bob"}:
            break
    assert done == {"ann", "bob"}
    for name in seen:
        assert len(seen[name]) == len(set(seen[name])), (name, seen[name])
    got = stored(service)
    assert all(len(got.get(q, [])) <= k[q] for q in ids)
    assert sum(len(v) for v in got.values()) == sum(k.values())  # every slot was filled
    for js in got.values():
        assert len({j["rater_id"] for j in js}) == len(js)


def test_the_next_pair_shows_at_once_and_is_replaced_if_another_rater_took_it(
    service, ui, pages, seed_pairs, add_rater
):
    ids = seed_pairs(3, k=1)
    token = add_rater("lou")
    rater = service.client(token)
    page = pages.open(token)
    first = wait_pair(page)
    assert first == ids[0]
    time.sleep(1.0)  # the page has fetched the likeliest next pair (ids[1]) by now
    # Another rater takes that pair (K = 1) before lou answers.
    other = service.client(add_rater("max"))
    assert other.next_pair().query_id == ids[1]
    answer(page, "left")
    # The page showed ids[1] at once, then the lease named ids[2], which replaced it.
    wait_text(page, f"Pair {ids[1]} went to other raters meanwhile; here is pair {ids[2]}")
    assert wait_pair(page, not_id=first) == ids[2]
    lease = lease_of(rater, ids[2])
    assert lease is not None and lease.query_id == ids[2]
    assert f"Stored ✓ pair {first}" in body(page)
    got = stored(service)
    assert list(got) == [first] and got[first][0]["rater_id"] == rater.me().id
    answer(page, "right")
    assert wait_pair_or_none(page, not_id=ids[2]) is None  # ids[1] went to max
    assert sorted(stored(service)) == [first, ids[2]]


def test_a_reload_resumes_the_session(service, ui, pages, seed_pairs, add_rater):
    seed_pairs(4)
    token = add_rater("carol")
    page = pages.open(token)
    first = wait_pair(page)
    answer(page, "left")
    second = wait_pair(page, not_id=first)
    page.reload()
    # The token came from the page's storage (the address has none now): same rater, same
    # held pair, the total kept.
    assert "token" not in page.url
    assert wait_pair(page) == second
    wait_text(page, "1 in total")
    assert "Signed in as carol" in body(page)
    answer(page, "right")
    wait_pair(page, not_id=second)
    assert sorted(stored(service)) == sorted([first, second])


def _canvas_box(page):
    return page.locator("canvas").first.bounding_box()


def _classes(img: np.ndarray) -> dict[str, int]:
    """Pixels by what they show. The renderer tone-maps meshes, so their colours are told
    apart by hue: the robot is the blue one, humans the robot sees are green. The arenas'
    bounds are dark grey lines (90, 90, 90) on the white page (the arenas have no floor
    fill: in software WebGL it cost a third of every frame)."""
    r, g, b = (img[..., i].astype(int) for i in range(3))
    grey = (np.abs(r - g) < 8) & (np.abs(g - b) < 8)
    return {
        "robot": int(((b > r + 50) & (b > g + 15)).sum()),
        "human_seen": int(((g > r + 30) & (g > b + 30)).sum()),
        "bounds": int((grey & (r >= 70) & (r < 120)).sum()),
        "background": int((grey & (r >= 250)).sum()),
    }


def test_a_screenshot_shows_both_segments_robots_and_humans(
    service, ui, pages, seed_pairs, add_rater, tmp_path
):
    from io import BytesIO

    from PIL import Image

    seed_pairs(1, n_humans=8, seed=3)
    page = pages.open(add_rater("dora"))
    wait_pair(page)
    page.keyboard.press(" ")  # pause, then step back to the first frame: a known still
    for _ in range(15):
        page.keyboard.press("ArrowLeft")
    page.wait_for_timeout(1000)
    # FAPL_WEB_SHOTS=DIR keeps the screenshot for a person to look at.
    path = Path(os.environ.get("FAPL_WEB_SHOTS", tmp_path)) / "labelling.png"
    png = page.screenshot(path=str(path))
    box = _canvas_box(page)
    img = np.asarray(Image.open(BytesIO(png)).convert("RGB"))
    x0, y0 = int(box["x"]), int(box["y"])
    x1, y1 = int(box["x"] + box["width"]), int(box["y"] + box["height"])
    panel = page.locator("text=Signed in as").first.bounding_box()["x"]
    x1 = min(x1, int(panel) - 20)
    mid = (x0 + x1) // 2
    halves = {"left": img[y0:y1, x0:mid], "right": img[y0:y1, mid:x1]}
    for side, half in halves.items():
        seen = _classes(half)
        assert seen["robot"] >= 30, (side, seen, str(path))  # a 0.3 m disc is ~60 px here
        assert seen["human_seen"] >= 100, (side, seen, str(path))  # this seed: some in view
        assert seen["bounds"] >= 500, (side, seen, str(path))  # 2 px lines round each arena
        assert seen["background"] > 50_000, (side, seen, str(path))


def test_bad_input_gets_a_clear_message_and_nothing_wrong_is_stored(
    service, ui, pages, seed_pairs, add_rater
):
    seed_pairs(4)
    token = add_rater("erin")
    page = pages.open(token)
    admin = service.client()
    # A stale pair: withdrawn while the rater watches it.
    stale = wait_pair(page)
    admin.cancel_query(stale)
    answer(page, "left")
    wait_text(page, f"Pair {stale} was no longer yours")
    after_stale = wait_pair(page, not_id=stale)
    assert stale not in stored(service)
    # A double keypress: one answer, for the pair that was watched.
    time.sleep(MIN_WATCH_SECONDS + 0.05)
    # Both presses in one task of the page: two playwright presses can reach the UI far
    # apart when software WebGL keeps a busy page's thread (the second, 0.3 s after the
    # next pair showed, would be a rater's answer to it).
    page.evaluate(
        """() => { for (let i = 0; i < 2; i++) {
            for (const type of ["keydown", "keyup"]) {
                document.documentElement.dispatchEvent(new KeyboardEvent(type,
                    {key: "1", code: "Digit1", keyCode: 49, which: 49, bubbles: true}));
            }
        } }"""
    )
    nxt = wait_pair(page, not_id=after_stale)
    page.wait_for_timeout(300)
    got = stored(service)
    assert [len(got.get(q, [])) for q in (after_stale, nxt)] == [1, 0]
    # Revoked mid-session: the next answer is refused in the page, nothing stored.
    rater_id = next(r.id for r in admin.list_raters() if r.name == "erin")
    admin.disable_rater(rater_id)
    answer(page, "right")
    wait_text(page, "Your access no longer works")
    assert nxt not in stored(service)
    page.keyboard.press("2")
    page.wait_for_timeout(200)
    assert nxt not in stored(service)


def test_a_tele_op_drive_is_recorded_and_read_back_from_the_store(
    service, ui, pages, seed_pairs, add_rater
):
    from trainer.demos import load_demonstrations

    page = pages.open(add_rater("frank"))
    wait_text(page, "Signed in as frank")
    page.get_by_role("tab", name="Drive").click()
    page.get_by_role("button", name="Start a drive").click()
    wait_text(page, "REC")
    for key in ("W", "W", "D"):
        page.keyboard.press(key.lower())
        page.wait_for_timeout(300)
    page.wait_for_timeout(1200)
    if os.environ.get("FAPL_WEB_SHOTS"):
        page.screenshot(path=str(Path(os.environ["FAPL_WEB_SHOTS"]) / "drive.png"))
    page.get_by_role("button", name="Finish and save").click()
    wait_text(page, "Stored ✓ as an expert demonstration")
    (demo,) = load_demonstrations(service.store_dir)
    assert demo.who == "frank" and demo.source == "expert" and len(demo) >= 6
    assert demo.final is not None
    actions = {tuple(round(a, 2) for a in r.action) for r in demo.steps}
    assert {(0.0, 0.25), (0.0, 0.5), (0.25, 0.5)} <= actions | {(0.0, 0.25)}, actions
    assert (0.25, 0.5) in actions
    assert demo.steps[0].action == (0.0, 0.0) or demo.steps[0].action[1] > 0


@pytest.mark.parametrize("who", ["nobody", "revoked"])
def test_no_labelling_without_a_working_token(service, ui, pages, seed_pairs, add_rater, who):
    seed_pairs(2)
    token = None
    if who == "revoked":
        token = add_rater("gina")
        admin = service.client()
        admin.disable_rater(next(r.id for r in admin.list_raters() if r.name == "gina"))
    page = pages.open(token)
    wait_text(page, "invite")
    assert "Pair" not in body(page)
    assert not stored(service)


def test_operator_and_admin_views(service, ui, pages, seed_pairs, add_rater, tmp_path):
    from web.operator import AdminTab, RunsTab

    seed_pairs(2)
    admin = service.client()
    page = pages.open(service.admin_token)
    wait_text(page, "Signed in as root")
    # Operators: launch from the form, see it listed, cancel it, watch its curves.
    page.get_by_role("tab", name="Runs").click()
    page.get_by_role("button", name="Launch").click()
    wait_text(page, "Launched job 1")
    (job,) = admin.list_jobs()
    assert job.kind == "sac" and job.config["humans"] == 5 and job.status == "queued"
    admin.report_metrics(job.id, [(s, "success_rate", s / 4) for s in range(4)])
    admin.report_metrics(job.id, [(3, "labels_used", 120.0)])
    wait_text(page, "queued")
    runs = next(p for t in ui.tabs.values() for p in t.extras if isinstance(p, RunsTab))
    assert "| heartbeat |" in runs.table.content and "| — |" in runs.table.content  # none yet
    # A worker claims it: the table shows its heartbeat's age and the worker.
    admin.claim_job("w-browser", lease_s=60)
    wait_text(page, "w-browser")
    assert re.search(r"\| \d+ s ago \| w-browser \|", runs.table.content), runs.table.content
    assert re.search(r"\d+ s ago\s+w-browser", body(page)), body(page)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and (
        len(runs.plots["success_rate"].data[0]) < 4 or runs.plots["labels_used"].data[1][0] == 0
    ):
        time.sleep(0.2)  # the tab refreshes itself every few seconds
    xs, ys = runs.plots["success_rate"].data
    assert list(xs) == [0, 1, 2, 3] and list(ys) == [0.0, 0.25, 0.5, 0.75]
    assert list(runs.plots["labels_used"].data[1]) == [120.0]
    page.get_by_role("button", name="Cancel job").click()
    wait_text(page, "Job 1 is cancelled")
    assert admin.list_jobs()[0].status == "cancelled"
    # Admins: an invite link made in the page signs the new rater in.
    page.get_by_role("tab", name="Admin").click()
    name = page.locator("xpath=//*[text()='Name']/following::input[1]")
    name.fill("zoe")
    name.press("Enter")
    page.wait_for_timeout(300)
    page.get_by_role("button", name="Create invite link").click()
    wait_text(page, "Invite link for zoe")
    link = re.search(r"(http://\S+/#token=\S+)", body(page)).group(1)
    other = pages.browser.new_context()
    pages.contexts.append(other)
    zoe = other.new_page()
    zoe.on("request", lambda r: pages.requests.append(r.url))
    zoe.goto(link)
    wait_text(zoe, "Signed in as zoe")
    wait_pair(zoe)
    wait_text(page, "zoe")  # the raters table lists her
    assert any(isinstance(p, AdminTab) for t in ui.tabs.values() for p in t.extras)
    with page.expect_download() as download:
        page.get_by_role("button", name="Download").click()
    saved = tmp_path / download.value.suggested_filename
    download.value.save_as(saved)
    assert saved.suffix == ".parquet" and saved.stat().st_size > 0


def test_a_closed_tab_releases_its_pair(service, ui, pages, seed_pairs, add_rater):
    seed_pairs(2)
    token = add_rater("ivy")
    page = pages.open(token)
    held = wait_pair(page)
    page.context.close()
    pages.contexts.remove(page.context)
    rater = service.client(token)
    assert rater.progress().current.query_id == held  # still held during the grace period
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and rater.progress().current is not None:
        time.sleep(0.25)
    p = rater.progress()
    assert p.current is None and p.skipped == 1  # back in the pool for the others
    other = service.client(add_rater("jay"))
    assert other.next_pair().query_id == held


def test_an_answer_the_service_never_acknowledged_is_sent_again_and_stored_once(
    service, browser, pages_in, seed_pairs, add_rater
):
    import httpx

    from web.app import WebApp

    class LoseAnswers(httpx.BaseTransport):
        """The first ``n`` answers to POST /judgements are lost after the judgement was
        sent (and stored): the UI cannot know whether it was."""

        def __init__(self, n: int) -> None:
            self.inner, self.n, self.sent = httpx.HTTPTransport(), n, 0

        def handle_request(self, request):
            response = self.inner.handle_request(request)
            if request.method == "POST" and request.url.path.endswith("/judgements"):
                self.sent += 1
                if self.n > 0:
                    self.n -= 1
                    response.read()
                    raise httpx.ReadError("connection reset")
            return response

    seed_pairs(2)
    transport = LoseAnswers(3)  # more than the UI's immediate retries: it waits and retries
    app = WebApp(service.url, port=0, transport=transport)
    try:
        page = pages_in(app.url).open(add_rater("kim"))
        first = wait_pair(page)
        answer(page, "right")
        wait_text(page, "Could not reach the service")
        wait_text(page, f"Stored ✓ pair {first}", timeout=20)
        wait_pair(page, not_id=first)
        got = stored(service)
        assert [len(got[q]) for q in got] == [1] and first in got
        assert transport.sent == 4
        assert "1 labelled this session" in body(page)
    finally:
        app.stop()


def test_a_database_outage_is_said_in_the_page_and_the_answer_kept_until_stored(
    service, browser, pages_in, seed_pairs, add_rater
):
    """While the service answers 503 ``database_unavailable`` (its database is down: the
    answer the service itself gives, tests/server/test_database_outage.py), the page says
    so and keeps the rater's answer; it is stored once when the database is back."""
    import httpx

    from web.app import WebApp

    class DatabaseDown(httpx.BaseTransport):
        """POST /judgements answers 503 as the service does while its database is down,
        ``n`` times, without reaching it."""

        def __init__(self, n: int) -> None:
            self.inner, self.n, self.refused = httpx.HTTPTransport(), n, 0

        def handle_request(self, request):
            if request.method == "POST" and request.url.path.endswith("/judgements") and self.n:
                self.n -= 1
                self.refused += 1
                return httpx.Response(
                    503,
                    json={
                        "detail": "the database is unavailable; retry",
                        "code": "database_unavailable",
                    },
                    headers={"Retry-After": "1"},
                    request=request,
                )
            return self.inner.handle_request(request)

    seed_pairs(2)
    transport = DatabaseDown(4)  # more than the UI's immediate retries: it waits and retries
    app = WebApp(service.url, port=0, transport=transport)
    try:
        page = pages_in(app.url).open(add_rater("lee"))
        first = wait_pair(page)
        answer(page, "left")
        wait_text(page, "The service cannot store it right now")
        assert "the database is unavailable" in body(page)
        assert "is kept and sent again" in body(page)
        assert stored(service) == {}  # nothing reached the database yet
        wait_text(page, f"Stored ✓ pair {first}", timeout=30)
        wait_pair(page, not_id=first)
        got = stored(service)
        assert [len(got[q]) for q in got] == [1] and first in got
        assert transport.refused == 4
    finally:
        app.stop()
