"""The web UI's app: one viser server, a session per browser tab, one playback thread.

``WebApp(api_url, host=..., port=...)`` serves viser's page (with :mod:`web.page`'s small
script) and, for every tab that connects, builds that tab's own GUI and scene in
``on_client_connect`` (``client.gui`` / ``client.scene``):

1. it reads the tab's token from the browser's localStorage (an invite link
   ``http://UI/#token=...`` puts it there; a reload finds it again, so the session resumes);
2. asks the API who that is (``GET /me``); no token or a refused one: a short page saying
   so and a box to paste a token, nothing else;
3. builds the tabs the role may use: Label and Drive for everyone, Runs for operators,
   Admin for admins. Every call goes through :class:`server.client.ApiClient` with this
   tab's token, so the UI can do nothing the API does not let that person do.

One thread (``playback``) advances every tab's replay or drive at ``tick_hz`` and draws the
frames; callbacks only change state. When a tab closes, the pair it held is released after
``release_grace`` seconds, unless the same rater came back (a reload) and holds it again.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import httpx
import numpy as np

from server.client import ApiClient, ApiError, ApiUnreachable, Me, Unauthorized
from web.labelling import POLL_SECONDS, LabelSession
from web.operator import AdminTab, RunsTab
from web.page import TOKEN_KEY, make_viser_server
from web.scene import reset_camera
from web.teleop import DriveTab

__all__ = ["WebApp"]

log = logging.getLogger(__name__)


def _report(future: Future) -> None:
    """Errors of background work never vanish: they are logged with their traceback."""
    exc = future.exception()
    if exc is not None:
        log.error("web: background task failed", exc_info=exc)


class SegmentCache:
    """Segment id → its rater-view steps, shared by the tabs (a segment's replay is the
    same for every rater), bounded LRU; concurrent misses for one id fetch it once."""

    def __init__(self, size: int = 256) -> None:
        self.size = size
        self._data: OrderedDict[str, list] = OrderedDict()
        self._inflight: dict[str, Future] = {}
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def get(self, api: ApiClient, segment_id: str) -> list:
        with self._lock:
            if segment_id in self._data:
                self._data.move_to_end(segment_id)
                self.hits += 1
                return self._data[segment_id]
            fut = self._inflight.get(segment_id)
            owner = fut is None
            if owner:
                fut = self._inflight[segment_id] = Future()
                self.misses += 1
        if not owner:
            return fut.result()
        try:
            steps = api.segment_steps(segment_id)
        except BaseException as exc:
            with self._lock:
                del self._inflight[segment_id]
            fut.set_exception(exc)
            raise
        with self._lock:
            self._data[segment_id] = steps
            while len(self._data) > self.size:
                self._data.popitem(last=False)
            del self._inflight[segment_id]
        fut.set_result(steps)
        return steps


@dataclass
class Tab:
    """What the app keeps of one connected tab."""

    client: object
    me: Me | None = None
    api: ApiClient | None = None
    label: LabelSession | None = None
    extras: list = field(default_factory=list)  # other per-tab parts with tick()/close()


class WebApp:
    """The UI server. ``api_url``: the labelling service; ``transport``: an httpx
    transport for every ApiClient (tests); ``tick_hz``: playback frames per second."""

    def __init__(
        self,
        api_url: str,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        tick_hz: float = 20.0,
        release_grace: float = 10.0,
        seed: int = 0,
        public_url: str | None = None,
        transport: httpx.BaseTransport | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.api_url = api_url.rstrip("/")
        self.tick_hz = float(tick_hz)
        self.release_grace = float(release_grace)
        self._transport = transport
        self._clock = clock
        self.segments = SegmentCache()
        self.executor = ThreadPoolExecutor(max_workers=8, thread_name_prefix="fapl-web")
        self.tabs: dict[int, Tab] = {}
        self._lock = threading.Lock()
        # rater id -> (query id, when to release it, the ApiClient to do it with)
        self._pending_release: dict[int, tuple[int, float, ApiClient]] = {}
        # rater id -> the session of a closed tab whose answer is still on its way
        self._settling: dict[int, LabelSession] = {}
        self._stop = threading.Event()
        self._seeds = np.random.default_rng(seed)  # tele-op scenarios: passed in, reproducible
        self._seed_lock = threading.Lock()
        self.ticks = 0
        self.server = make_viser_server(host, port, label="fapl labelling")
        self.server.gui.main_panel.dock_right()  # the controls beside the scene, not over it
        self.server.gui.configure_theme(
            control_width="large",
            show_share_button=False,
            dark_mode=False,
        )
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self.public_url = (public_url or self.url).rstrip("/")
        self._thread = threading.Thread(target=self._playback, name="playback", daemon=True)
        self._thread.start()

    def next_seed(self) -> int:
        """The scenario seed of the next tele-op drive (from the app's ``seed``)."""
        with self._seed_lock:
            return int(self._seeds.integers(2**31))

    def invite_link(self, token: str) -> str:
        """The link that signs a rater in (the token rides in the fragment: web.page)."""
        return f"{self.public_url}/#token={token}"

    @property
    def url(self) -> str:
        host = self.server.get_host()
        return f"http://{host}:{self.server.get_port()}"

    def api_client(self, token: str | None) -> ApiClient:
        return ApiClient(self.api_url, token, transport=self._transport)

    def health(self) -> dict[str, object]:
        """The UI's own health and the API's as the UI sees it."""
        try:
            api = self.api_client(None).health()
        except (ApiError, ApiUnreachable) as exc:
            api = {"status": "unreachable", "error": str(exc)}
        return {"status": "ok", "tabs": len(self.tabs), "api": api}

    # -- tabs -----------------------------------------------------------------------------

    def _on_connect(self, client) -> None:
        tab = Tab(client=client)
        with self._lock:
            self.tabs[client.client_id] = tab
        try:
            token = client.local_storage.get_item(TOKEN_KEY, timeout=10)
        except (RuntimeError, TimeoutError) as exc:
            log.info("tab %s: no token read: %s", client.client_id, exc)
            token = None
        self._sign_in(tab, token)

    def _sign_in(self, tab: Tab, token: str | None, *, note: str = "") -> None:
        if not token:
            self._ask_for_token(
                tab, note or "Open the invite link you were sent to start labelling."
            )
            return
        api = self.api_client(token)
        try:
            me = api.me()
        except Unauthorized:
            api.close()
            self._ask_for_token(
                tab, "This invite does not work (it was revoked or mistyped). Ask for a new link."
            )
            return
        except (ApiError, ApiUnreachable) as exc:
            api.close()
            self._ask_for_token(tab, f"The labelling service cannot be reached right now ({exc}).")
            return
        tab.me, tab.api = me, api
        with self._lock:  # a reload: the pair this rater held is theirs again
            self._pending_release.pop(me.id, None)
        self._build(tab)

    def _ask_for_token(self, tab: Tab, message: str) -> None:
        gui = tab.client.gui
        gui.reset()
        gui.add_markdown(f"### fapl labelling\n{message}")
        box = gui.add_text("Token", initial_value="")
        go = gui.add_button("Start")

        def start(_event) -> None:
            token = box.value.strip()
            if token:
                tab.client.local_storage.set_item(TOKEN_KEY, token)
                self._sign_in(tab, token)

        go.on_click(start)

    def _build(self, tab: Tab) -> None:
        client, me = tab.client, tab.me
        client.gui.reset()
        reset_camera(client)
        client.gui.add_markdown(f"Signed in as **{me.name}** ({me.role})")
        tabs = client.gui.add_tab_group()
        with tabs.add_tab("Label"):
            tab.label = LabelSession(
                client, tab.api, self.segments.get, self.executor, clock=self._clock
            )
        with tabs.add_tab("Drive"):
            tab.extras.append(DriveTab(client, tab.api, self, tab))
        if me.has_role("operator"):
            with tabs.add_tab("Runs"):
                tab.extras.append(RunsTab(client, tab.api, self.executor))
        if me.has_role("admin"):
            with tabs.add_tab("Admin"):
                tab.extras.append(AdminTab(client, tab.api, self.executor, self.public_url))
        with self._lock:  # a reload: the answer the closed tab still stores comes first
            before = self._settling.pop(me.id, None)
        self.executor.submit(tab.label.start, before).add_done_callback(_report)

    def _on_disconnect(self, client) -> None:
        with self._lock:
            tab = self.tabs.pop(client.client_id, None)
        if tab is None or tab.me is None:
            return
        for part in tab.extras:
            close = getattr(part, "close", None)
            if close is not None:
                close()
        label = tab.label
        if label is not None and not label.idle.is_set():
            # An answer is on its way: it is still stored (and retried), then the client is
            # closed; a reload of this rater waits for it (LabelSession.start).
            with self._lock:
                self._settling[tab.me.id] = label

            def settled(label=label, api=tab.api, rater_id=tab.me.id) -> None:
                with self._lock:
                    if self._settling.get(rater_id) is label:
                        del self._settling[rater_id]
                api.close()

            label.close(settled)
            return
        held = label.held_pair() if label is not None else None
        if held is None:
            tab.api.close()
            return
        with self._lock:
            self._pending_release[tab.me.id] = (held, self._clock() + self.release_grace, tab.api)

    def _release_due(self, now: float) -> None:
        with self._lock:
            due = [(rid, v) for rid, v in self._pending_release.items() if v[1] <= now]
            for rid, _ in due:
                del self._pending_release[rid]
        for rid, (query_id, _, api) in due:
            if self._shown_elsewhere(rid, query_id):  # a reload that connected first
                api.close()
                continue

            def release(api=api, query_id=query_id, rid=rid) -> None:
                try:
                    api.release(query_id)
                    log.info("released pair %s of rater %s (tab closed)", query_id, rid)
                except (ApiError, ApiUnreachable) as exc:
                    log.info("could not release pair %s of rater %s: %s", query_id, rid, exc)
                finally:
                    api.close()

            self.executor.submit(release).add_done_callback(_report)

    def _shown_elsewhere(self, rater_id: int, query_id: int) -> bool:
        """Whether an open tab of ``rater_id`` shows ``query_id`` (then it stays leased)."""
        with self._lock:
            tabs = list(self.tabs.values())
        return any(
            t.me is not None
            and t.me.id == rater_id
            and t.label is not None
            and t.label.held_pair() == query_id
            for t in tabs
        )

    # -- the playback thread --------------------------------------------------------------

    def _playback(self) -> None:
        period = 1.0 / self.tick_hz
        last = self._clock()
        while not self._stop.wait(period):
            now = self._clock()
            wall, last = now - last, now
            self.ticks += 1
            with self._lock:
                tabs = list(self.tabs.values())
            for tab in tabs:
                try:
                    self._tick_tab(tab, wall, now)
                except Exception:  # one tab's failure must not stop everyone's replay
                    log.exception("web: tab %s failed to draw", tab.client.client_id)
            self._release_due(now)

    def _tick_tab(self, tab: Tab, wall: float, now: float) -> None:
        s = tab.label
        if s is not None:
            if s.state == "empty" and now >= s.next_poll:
                s.next_poll = now + POLL_SECONDS
                self.executor.submit(s.poll).add_done_callback(_report)
            s.tick(wall)
        for part in tab.extras:
            tick = getattr(part, "tick", None)
            if tick is not None:
                tick(wall)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.server.stop()
        self.executor.shutdown(wait=False, cancel_futures=True)
