"""Tele-op: a person drives the robot live in the simulator; the episode becomes an expert
demonstration (the EB experience of the paper).

**Keys.** viser reports a hotkey when the key goes down (auto-repeat included) and never
when it comes up, so no key can be "held" reliably. Driving is therefore by velocity
commands that stay until changed: each press of **W / S** adds +/-0.25 m/s to the robot's
velocity along y (up / down on the screen), **A / D** along x (left / right), and **X**
stops. Holding a key repeats its press, so it keeps accelerating up to the robot's top
speed (1 m/s; the command is clipped to it, as the env's action is a velocity).

**Time.** The app's playback thread steps the simulator at real time: one step of
``time_step`` (0.25 s) per 0.25 s of wall clock, with the command current at that moment.

**Recording.** While a drive runs, a red REC line shows its time. When the episode ends
(goal, collision, time-out) or the driver presses *Finish and save*, the steps and the
final state go to ``POST /api/v1/demonstrations`` (:meth:`server.client.ApiClient.
store_demonstration`), which stores them in the segment store as ``source="expert"``
segments under the driver's name. *Discard* drops the drive. A failed upload is retried;
sending the same episode twice stores it once.
"""

from __future__ import annotations

import logging
import math
import threading

import numpy as np

from envsim.demonstration import Demonstration, final_state_of
from envsim.env import CrowdEnv
from envsim.record import StepEvents, StepRecord
from server.client import ApiClient, ApiError, ApiUnreachable
from web.scene import PairScene

__all__ = ["DriveTab", "NUDGE", "KEYS", "command_after"]

log = logging.getLogger(__name__)

NUDGE = 0.25  # m/s added to the command per key press
#: key -> the change of the velocity command it makes (None: stop)
KEYS: dict[str, tuple[float, float] | None] = {
    "W": (0.0, NUDGE),
    "S": (0.0, -NUDGE),
    "A": (-NUDGE, 0.0),
    "D": (NUDGE, 0.0),
    "X": None,
}


def command_after(command: tuple[float, float], key: str, v_max: float) -> tuple[float, float]:
    """The velocity command after pressing ``key`` (see :data:`KEYS`), at most ``v_max``."""
    delta = KEYS[key]
    if delta is None:
        return (0.0, 0.0)
    vx, vy = command[0] + delta[0], command[1] + delta[1]
    speed = math.hypot(vx, vy)
    if speed > v_max:
        vx, vy = vx * v_max / speed, vy * v_max / speed
    return (round(vx, 10), round(vy, 10))


class DriveTab:
    """One tab's tele-op. ``app`` gives the seed sequence and executor, ``tab`` the label
    session to hide while driving."""

    def __init__(self, client, api: ApiClient, app, tab, *, humans: int = 5) -> None:
        self.client, self.api, self.app, self.tab = client, api, app, tab
        self.humans = humans
        self.lock = threading.RLock()
        self.state = "idle"  # idle | driving | saving
        self.env: CrowdEnv | None = None
        self.records: list[StepRecord] = []
        self.command = (0.0, 0.0)
        self._since = 0.0
        self.last_stored = None
        self.scene = PairScene(client.scene, prefix="/drive", offsets=(0.0,), labels=("Drive",))
        gui = client.gui
        gui.add_markdown(
            "Drive the robot to its goal (the gold ring) among people. **W A S D** change its "
            "velocity by 0.25 m/s (hold to keep accelerating), **X** stops. The drive is "
            "recorded as an expert demonstration."
        )
        self.rec = gui.add_html("<span></span>")
        self.note = gui.add_markdown(" ")
        self.b_start = gui.add_button("Start a drive", color="green")
        self.b_finish = gui.add_button("Finish and save", disabled=True)
        self.b_discard = gui.add_button("Discard", color="red", disabled=True)
        self.b_start.on_click(lambda _e: self.start())
        self.b_finish.on_click(lambda _e: self.finish())
        self.b_discard.on_click(lambda _e: self.discard())
        for key in KEYS:
            cmd = gui.add_command(f"Drive: {key}", hotkey=key)
            cmd.on_trigger(lambda _e, key=key: self.press(key))

    # -- controls -------------------------------------------------------------------------

    def start(self) -> None:
        with self.lock:
            if self.state != "idle":
                return
            seed = self.app.next_seed()
            self.env = CrowdEnv(preset="fapl", humans=self.humans)
            self.env.reset(seed=seed)
            self.records, self.command, self._since = [], (0.0, 0.0), 0.0
            self.state = "driving"
            if self.tab.label is not None:
                self.tab.label.suspend(True)
            self._buttons()
            self.note.content = f"Driving (scenario seed {seed}). Reach the gold ring."
            self._draw()

    def press(self, key: str) -> None:
        with self.lock:
            if self.state != "driving" or self.env is None:
                return
            self.command = command_after(self.command, key, self.env.config.robot_v_max)

    def finish(self) -> None:
        with self.lock:
            if self.state != "driving":
                return
            if not self.records:
                self.discard()
                return
            self._save_locked()

    def discard(self) -> None:
        with self.lock:
            if self.state != "driving":
                return
            self._end_locked("Drive discarded; nothing was stored.")

    # -- the simulation (the app's playback thread) ----------------------------------------

    def tick(self, wall: float) -> None:
        with self.lock:
            if self.state != "driving" or self.env is None:
                return
            self._since += wall
            dt = self.env.config.time_step
            stepped = False
            while self._since >= dt and self.state == "driving":
                self._since -= dt
                _, _, terminated, truncated, info = self.env.step(np.array(self.command))
                self.records.append(self.env.step_record)
                stepped = True
                if terminated or truncated:
                    self._draw()
                    self._save_locked(outcome=info.get("outcome"))
                    return
            if stepped:
                self._draw()

    def _current(self) -> StepRecord:
        """The state now (the start of the next step) as a record, for drawing."""
        final = final_state_of(self.env.full_state().as_batch(), 0)
        last = self.records[-1] if self.records else None
        return StepRecord(
            step=len(self.records),
            t=len(self.records) * self.env.config.time_step,
            robot=final.robot,
            humans=final.humans,
            action=self.command,
            events=last.events if last is not None else StepEvents(),
        )

    def _draw(self) -> None:
        fov = self.env.config.fov
        views = [r.rater_view(fov) for r in self.records] + [self._current().rater_view(fov)]
        with self.client.atomic():
            self.scene.show(views)
            self.scene.draw(views[-1].t)
            self.scene.set_visible(True)
            t = len(self.records) * self.env.config.time_step
            self.rec.content = (
                '<span style="color:#d62728;font-weight:bold">&#9679; REC</span> '
                f"{t:5.2f} s · command ({self.command[0]:+.2f}, {self.command[1]:+.2f}) m/s"
            )

    # -- saving ---------------------------------------------------------------------------

    def _save_locked(self, outcome: str | None = None) -> None:
        demo = Demonstration(
            steps=tuple(self.records),
            final=final_state_of(self.env.full_state().as_batch(), 0),
            source="expert",
            run="teleop",
            episode=0,
            who=self.tab.me.name if self.tab.me else "unknown",
            preset="fapl",
        )
        self.state = "saving"
        self._buttons()
        self.note.content = f"Saving the drive ({len(demo)} steps, {outcome or 'stopped'}) ..."
        self.app.executor.submit(self._upload, demo)

    def _upload(self, demo: Demonstration, attempts: int = 4) -> None:
        for attempt in range(attempts):
            try:
                stored = self.api.store_demonstration(demo)
            except ApiUnreachable as exc:
                log.info("drive upload failed (attempt %d): %s", attempt + 1, exc)
                threading.Event().wait(0.5 * 2**attempt)
                continue
            except ApiError as exc:
                with self.lock:
                    self._end_locked(
                        f"The service refused the drive ({exc.detail}); nothing was stored."
                    )
                return
            with self.lock:
                self.last_stored = stored
                self._end_locked(
                    f"Stored ✓ as an expert demonstration: {stored.steps} steps, "
                    f"{stored.outcome or 'stopped'} (run {stored.run})."
                )
            return
        with self.lock:
            self._end_locked("Could not reach the service: the drive was not stored.")

    def _end_locked(self, message: str) -> None:
        self.state = "idle"
        self.env = None
        self.rec.content = "<span></span>"
        self.note.content = message
        self.scene.set_visible(False)
        if self.tab.label is not None:
            self.tab.label.suspend(False)
        self._buttons()

    def _buttons(self) -> None:
        driving = self.state == "driving"
        self.b_start.disabled = self.state != "idle"
        self.b_finish.disabled = not driving
        self.b_discard.disabled = not driving

    def close(self) -> None:
        with self.lock:
            self.state = "idle"
            self.env = None
