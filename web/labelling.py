"""A rater's labelling session in one browser tab: the pair, its replay, the three answers.

States: ``loading`` (asking for a pair) → ``watching`` (a pair is shown; the answers are
live) → ``submitting`` (an answer is on its way; further answers are refused with a word)
→ ``loading`` again once the server has stored it. ``pending``: the answer is on its way
and the pair likely to come next is already shown (see below); its answers go live once
the answer before is stored and the pair leased. ``empty``: nothing waits for this rater;
the app polls and the next pair appears by itself. ``stopped``: the token no longer works
(revoked); nothing more is sent.

A judgement counts (and the page says "stored") only after the API answered 2xx. A failed
connection or a 5xx is retried, with the same body, until it is stored or refused: the API
stores an identical repeat once, so nothing is lost or counted twice. A refusal (the pair
is no longer yours, the query was withdrawn) says so in the page and moves on; nothing is
stored for it.

While a pair is shown, the replays of the pairs likely to come next (``GET /pairs/upcoming``)
are fetched into the app's segment cache. When the rater answers, the likeliest one is
drawn at once, before the answer is stored (state ``pending``): the answer is stored, then
the next pair leased. The lease is almost always that pair; then it simply goes live. If
another rater took it meanwhile, the pair the lease names replaces it, with a word.

A tab that closes while an answer is on its way still stores it (retrying as above) and
leases nothing more; a reload of the same rater waits for that (:meth:`LabelSession.start`)
so it resumes after the stored answer, not before it.

The answer is mapped from display order to DB order by :func:`server.client.label_for`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor

from server.client import (
    ApiClient,
    ApiError,
    ApiUnreachable,
    Choice,
    Conflict,
    NotFound,
    Pair,
    PairHint,
    Unauthorized,
)
from web.playback import SPEEDS, Playback
from web.scene import PairScene, reset_camera

__all__ = ["LabelSession", "CHOICE_TEXT", "RETRY_SECONDS"]

log = logging.getLogger(__name__)

CHOICE_TEXT = {"left": "left better", "right": "right better", "equal": "equal"}
RETRY_SECONDS = 2.0  # between attempts to store an answer the service did not acknowledge
POLL_SECONDS = 3.0  # between looks for new pairs while none waits
PREFETCH_PAIRS = 2  # ordinary pairs whose replay is fetched ahead (plus the next gold one)
#: Answers sooner than this after a pair appeared are ignored (with a word): a double
#: keypress must not judge the next pair unseen.
MIN_WATCH_SECONDS = 0.3
#: How long a new tab waits for the answer a closed tab of the same rater still stores.
SETTLE_SECONDS = 10.0
#: While a replay plays, its time slider moves at most this often, s.
SLIDER_SECONDS = 0.25


class LabelSession:
    """One tab's labelling. ``client``: the viser ClientHandle; ``api``: the rater's own
    :class:`ApiClient`; ``steps_of``: segment id → its rater-view steps (cached by the app);
    ``executor``: where background work (retries, polls) runs; ``clock``: monotonic s."""

    def __init__(
        self,
        client,
        api: ApiClient,
        steps_of: Callable[[ApiClient, str], list],
        executor: Executor,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.client = client
        self.api = api
        self._steps_of = steps_of
        self._executor = executor
        self._clock = clock
        self.lock = threading.RLock()
        self.state = "loading"
        self.pair: Pair | None = None
        self.playback: Playback | None = None
        self.shown_at = 0.0
        self.labelled = 0  # stored in this session
        self.total = 0  # stored by this rater, all sessions
        self.waiting = 0
        self.next_poll = 0.0
        self.last_note = ""
        self.suspended = False  # True while the tab drives (web.teleop): the pair is hidden
        self.shown: int | None = None  # the query id on screen (leased or pending)
        self.sending: int | None = None  # the query id whose answer is on its way
        # The likeliest next pair with both replays fetched (display order), and the
        # number of the pair it was fetched after (self._generation).
        self._next: tuple[PairHint, list, list] | None = None
        self._generation = 0
        self.closed = False  # the tab is gone: store what is on its way, lease nothing
        self._then: Callable[[], None] | None = None  # run once settled after closing
        self.idle = threading.Event()  # set while no answer is on its way
        self.idle.set()
        self._slider_synced = 0.0  # when the playing replay last moved the slider
        self.scene = PairScene(client.scene)
        self._build_gui()

    # -- gui ------------------------------------------------------------------------------

    def _build_gui(self) -> None:
        gui = self.client.gui
        self.status = gui.add_markdown("Loading a pair ...")
        self.b_left = gui.add_button("Left better  [1]", color="blue")
        self.b_right = gui.add_button("Right better  [2]", color="blue")
        self.b_equal = gui.add_button("Equal  [3]", color="gray")
        self.note = gui.add_markdown("Answer with the buttons or the keys 1, 2, 3.")
        with gui.add_folder("Replay"):
            self.b_play = gui.add_button("Play / pause  [space]")
            self.b_restart = gui.add_button("Restart")
            self.slider = gui.add_slider("Time (s)", min=0.0, max=1.0, step=0.05, initial_value=0.0)
            self.speed = gui.add_dropdown(
                "Speed", options=[f"{s:g}x" for s in SPEEDS], initial_value="1x"
            )
            self.loop = gui.add_checkbox("Loop", initial_value=False)
            gui.add_markdown("Arrows ← → step back / forward.")
            self.b_view = gui.add_button("Reset view")
        self.b_skip = gui.add_button("Skip this pair", color="gray")
        for button, choice in (
            (self.b_left, "left"),
            (self.b_right, "right"),
            (self.b_equal, "equal"),
        ):
            button.on_click(lambda _e, c=choice: self.choose(c))
        self.b_play.on_click(lambda _e: self.control("toggle"))
        self.b_restart.on_click(lambda _e: self.control("restart"))
        self.b_skip.on_click(lambda _e: self.skip())
        self.b_view.on_click(lambda _e: reset_camera(self.client))
        self.slider.on_update(self._on_slider)
        self.speed.on_update(lambda e: e.client is not None and self._on_speed())
        self.loop.on_update(lambda e: e.client is not None and self._on_loop())
        hotkeys = (
            ("Left better", "1", lambda: self.choose("left")),
            ("Right better", "2", lambda: self.choose("right")),
            ("Equal", "3", lambda: self.choose("equal")),
            ("Play / pause", "space", lambda: self.control("toggle")),
            ("Step back", "arrowleft", lambda: self.control("back")),
            ("Step forward", "arrowright", lambda: self.control("forward")),
        )
        self.commands = []
        for label, key, fn in hotkeys:
            cmd = gui.add_command(label, hotkey=key)
            cmd.on_trigger(lambda _e, fn=fn: fn())
            self.commands.append(cmd)

    def _say(self, text: str) -> None:
        self.last_note = text
        self.note.content = text

    def _status_text(self) -> str:
        counts = (
            f"{self.labelled} labelled this session · {self.total} in total · "
            f"{self.waiting} waiting"
        )
        if self.state == "empty":
            return f"**No pairs right now.** New ones appear here by themselves.  \n{counts}"
        if self.shown is None:
            return f"Loading a pair ...  \n{counts}"
        return f"**Pair {self.shown}** — which robot moves better among people?  \n{counts}"

    def _set_answers_enabled(self, enabled: bool) -> None:
        for b in (self.b_left, self.b_right, self.b_equal, self.b_skip):
            b.disabled = not enabled

    # -- pairs ----------------------------------------------------------------------------

    def start(self, after: LabelSession | None = None) -> None:
        """Show the pair this rater holds or the next one (called once connected).
        ``after``: a closed tab's session of the same rater (a reload): its answer on the
        way is stored first (up to :data:`SETTLE_SECONDS`)."""
        if after is not None:
            after.idle.wait(SETTLE_SECONDS)
        try:
            self.total = self.api.progress().judged
        except Unauthorized:
            self._stop()
            return
        self.load_next()

    def load_next(self) -> None:
        """Lease the next pair and draw it (unless it is the pair already shown while the
        answer before was stored), or show that none waits."""
        try:
            pair = self.api.next_pair()
            steps = None
            if pair is not None and not self._is_shown(pair):
                left, right = pair.shown()
                steps = self._fetch(left.id, right.id)
        except Unauthorized:
            self._stop()
            return
        except (ApiError, ApiUnreachable) as exc:
            log.warning("rater %s: could not load a pair: %s", self.api.base_url, exc)
            with self.lock:
                self.state, self.pair, self.shown = "empty", None, None
                self.scene.set_visible(False)
                self.next_poll = self._clock() + POLL_SECONDS
                self._say(f"Could not load a pair ({exc}); trying again in a moment.")
                self.status.content = self._status_text()
            self._settle()
            return
        with self.lock, self.client.atomic():
            guessed = self.shown if self.state == "pending" else None
            if pair is None:
                self.state, self.pair, self.playback, self.shown = "empty", None, None, None
                self.next_poll = self._clock() + POLL_SECONDS
                self.scene.set_visible(False)
                self._set_answers_enabled(False)
            elif steps is None:  # drawn already, while the answer before was stored
                self.pair = pair
                self.state = "watching"
                self._set_answers_enabled(True)
            else:
                self._present(pair.query_id, steps)
                self.pair = pair
                self.state = "watching"
                self._set_answers_enabled(True)
            self._next = None  # the next prefetch finds the pair after this one
            if guessed is not None and (pair is None or pair.query_id != guessed):
                self._say(
                    f"{self.last_note} Pair {guessed} went to other raters meanwhile"
                    + ("." if pair is None else f"; here is pair {pair.query_id}.")
                )
            self.status.content = self._status_text()
        self._settle()
        self._executor.submit(self._refresh_counts)
        if pair is not None:
            self._executor.submit(self._prefetch, self._generation)

    def _is_shown(self, pair: Pair) -> bool:
        """Whether ``pair`` is what the screen shows already (pending, in its order)."""
        with self.lock:
            hint = self._next[0] if self._next is not None else None
            return (
                self.state == "pending"
                and self.shown == pair.query_id
                and hint is not None
                and hint.query_id == pair.query_id
                and hint.display_order == pair.display_order
            )

    def _present(self, query_id: int, steps: tuple[list, list]) -> None:
        """Draw a pair (its steps in display order) from its start; under the lock, in
        ``client.atomic()``."""
        duration = self.scene.show(*steps)
        self.scene.set_visible(not self.suspended)
        self.shown = query_id
        self._generation += 1
        self.playback = Playback(duration=duration, speed=self._speed_value(), loop=self.loop.value)
        self.slider.max = max(duration, 0.05)
        self.slider.value = 0.0
        self.shown_at = self._clock()

    def _prefetch(self, generation: int) -> None:
        """Fetch the replay of the pairs likely to come next, while the rater judges this
        one; the likeliest is kept to be shown the moment the rater answers."""
        try:
            hints = self.api.upcoming_pairs(PREFETCH_PAIRS)
            for i, hint in enumerate(hints):
                if self.state == "stopped" or self.closed:
                    return
                left, right = (self._steps_of(self.api, sid) for sid in hint.shown())
                if i == 0:
                    with self.lock:
                        if generation == self._generation and self.state == "watching":
                            self._next = (hint, left, right)
        except (ApiError, ApiUnreachable) as exc:
            log.info("prefetch failed (the next pair is fetched when it comes): %s", exc)

    def _fetch(self, left_id: str, right_id: str) -> tuple[list, list]:
        """Both segments' steps, fetched at once (the second on the executor)."""
        other = self._executor.submit(self._steps_of, self.api, right_id)
        left = self._steps_of(self.api, left_id)
        return left, other.result()

    def _refresh_counts(self) -> None:
        try:
            p = self.api.progress()
        except (ApiError, ApiUnreachable):
            return
        with self.lock:
            self.total, self.waiting = p.judged, p.available
            self.status.content = self._status_text()

    def poll(self) -> None:
        """While nothing waits: look again (the app calls this every few seconds)."""
        with self.lock:
            if self.state != "empty":
                return
            self.state = "loading"
        self.load_next()

    # -- answers --------------------------------------------------------------------------

    def choose(self, choice: Choice) -> None:
        """The rater's answer about the pair as shown (a button or hotkey 1 / 2 / 3)."""
        with self.lock:
            if self.state in ("submitting", "pending"):
                self._say(f"Your answer to pair {self.sending} is being stored; one moment.")
                return
            if self.state != "watching" or self.pair is None:
                self._say(
                    "Your access no longer works: nothing more is sent."
                    if self.state == "stopped"
                    else "There is no pair to judge right now."
                )
                return
            watched = self._clock() - self.shown_at
            if watched < MIN_WATCH_SECONDS:
                self._say(
                    f"Pair {self.pair.query_id} has just appeared: watch it first (that "
                    "key press was ignored)."
                )
                return
            pair = self.pair
            ms = int(watched * 1000)
            self.state, self.sending, self.pair = "submitting", pair.query_id, None
            self.idle.clear()
            with self.client.atomic():
                nxt, self._next = self._next, None
                if nxt is not None and nxt[0].query_id != pair.query_id and not self.closed:
                    # The likeliest next pair, at once: its answers wait for the lease
                    # (refused with a word until then; the buttons stay as they are, so
                    # the browser redraws no more than the new pair).
                    self._present(nxt[0].query_id, (nxt[1], nxt[2]))
                    self._next = nxt
                    self.state = "pending"
                    self.status.content = self._status_text()
                else:
                    self._set_answers_enabled(False)
                self._say(f"Storing your answer to pair {pair.query_id} ...")
        self._store(pair, choice, ms)

    def _store(self, pair: Pair, choice: Choice, ms: int) -> None:
        try:
            j = self.api.judge(pair, choice, ms, retries=2, backoff=0.1)
        except (Conflict, NotFound) as exc:
            self._say(
                f"Pair {pair.query_id} was no longer yours to judge ({exc.detail}). Nothing "
                "was stored for it."
            )
            self._after_answer()
            return
        except Unauthorized:
            self._stop()
            return
        except (ApiUnreachable, ApiError) as exc:
            if isinstance(exc, ApiError) and exc.status < 500:
                self._say(f"The service refused the answer ({exc.detail}); nothing was stored.")
                self._after_answer()
                return
            why = (
                "Could not reach the service"
                if isinstance(exc, ApiUnreachable)
                else f"The service cannot store it right now ({exc.detail})"
            )
            self._say(
                f"{why}; your answer to pair {pair.query_id} is kept and "
                f"sent again in {RETRY_SECONDS:g} s."
            )
            self._executor.submit(self._retry_later, pair, choice, ms)
            return
        with self.lock:
            self.labelled += 1
            self.total += 1
            self._say(f"Stored ✓ pair {j.query_id}: {CHOICE_TEXT[choice]}.")
        self._after_answer()

    def _after_answer(self) -> None:
        """The answer on its way is settled (stored or refused): lease the next pair, unless
        the tab is gone."""
        with self.lock:
            self.sending = None
            closed = self.closed
            if closed or self.state == "submitting":
                self.state = "loading"  # (closed: the pair shown ahead is nobody's)
        if closed:
            self._settle()
            return
        self.load_next()

    def _retry_later(self, pair: Pair, choice: Choice, ms: int) -> None:
        time.sleep(RETRY_SECONDS)
        if self.state == "stopped":
            return
        self._store(pair, choice, ms)

    def skip(self) -> None:
        with self.lock:
            if self.state != "watching" or self.pair is None:
                return
            pair, self.state = self.pair, "loading"
        try:
            self.api.release(pair.query_id)
        except Unauthorized:
            self._stop()
            return
        except (ApiError, ApiUnreachable) as exc:
            self._say(f"Could not skip pair {pair.query_id}: {exc}")
        else:
            self._say(f"Skipped pair {pair.query_id}.")
        self.load_next()

    def _stop(self) -> None:
        with self.lock:
            self.state, self.pair, self.shown, self.sending = "stopped", None, None, None
            self.scene.set_visible(False)
            self._set_answers_enabled(False)
            self._say(
                "**Your access no longer works** (the invite was revoked or has expired). "
                "Nothing more is sent; ask the person who invited you for a new link."
            )
            self.status.content = "Labelling stopped."
        self._settle()

    def _settle(self) -> None:
        """No answer is on its way any more (unless one still is): run what waited for it."""
        with self.lock:
            if self.state in ("submitting", "pending"):
                return
            self.idle.set()
            then = None
            if self.closed:
                then, self._then = self._then, None
        if then is not None:
            then()

    def close(self, then: Callable[[], None]) -> None:
        """The tab is gone: an answer on its way is still stored, nothing more is leased;
        ``then`` runs once that is settled (at once if nothing is on its way)."""
        with self.lock:
            self.closed = True
            self._then = then
        self._settle()

    # -- playback -------------------------------------------------------------------------

    def _speed_value(self) -> float:
        return float(self.speed.value.rstrip("x"))

    def control(self, action: str) -> None:
        with self.lock:
            p = self.playback
            if p is None:
                return
            if action == "toggle":
                p.toggle()
            elif action == "restart":
                p.restart()
            elif action == "back":
                p.scrub(-1)
            elif action == "forward":
                p.scrub(+1)
            self._draw_locked(sync_slider=True)

    def _on_slider(self, event) -> None:
        if event.client is None:  # our own update of the slider
            return
        with self.lock:
            if self.playback is not None:
                self.playback.playing = False
                self.playback.seek(self.slider.value)
                self._draw_locked(sync_slider=False)

    def _on_speed(self) -> None:
        with self.lock:
            if self.playback is not None:
                self.playback.set_speed(self._speed_value())

    def _on_loop(self) -> None:
        with self.lock:
            if self.playback is not None:
                self.playback.loop = bool(self.loop.value)

    def tick(self, wall_seconds: float) -> None:
        """Advance the replay (the app's playback thread calls this at its rate)."""
        with self.lock:
            p = self.playback
            # Only while the rater watches: once an answer is on its way, the browser's
            # next frame should be the next pair, not more of this one (pending: the next
            # pair is the one shown, and plays).
            if self.state not in ("watching", "pending") or p is None:
                return
            if p.advance(wall_seconds):
                # The slider follows the replay a few times a second (and where it stops):
                # each move redraws the page's panel, which the browser pays for in every
                # frame it changes (without a GPU, on the same core as the scene).
                now = self._clock()
                sync = not p.playing or now - self._slider_synced >= SLIDER_SECONDS
                if sync:
                    self._slider_synced = now
                self._draw_locked(sync_slider=sync)

    def _draw_locked(self, *, sync_slider: bool) -> None:
        p = self.playback
        with self.client.atomic():
            self.scene.draw(p.position)
            if sync_slider:
                self.slider.value = round(p.position / 0.05) * 0.05

    # -- lifetime -------------------------------------------------------------------------

    def suspend(self, suspended: bool) -> None:
        """Hide the pair while the tab drives the robot; show it again afterwards."""
        with self.lock:
            self.suspended = suspended
            self.scene.set_visible(not suspended and self.shown is not None)

    def held_pair(self) -> int | None:
        """The query id of the pair this tab shows and holds, if any."""
        with self.lock:
            return self.pair.query_id if self.state == "watching" and self.pair else None
