"""The playback clock of a pair's replay: play/pause, restart, scrub, speed, loop.

Pure logic (no viser): the labelling session owns one, the app's playback thread advances
it with the wall-clock time that passed, and the scene draws :attr:`Playback.position`.
Times are simulated seconds from the start of the pair's replay.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["SPEEDS", "Playback"]

#: The speeds a rater can pick (x real time).
SPEEDS: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)


@dataclass
class Playback:
    """``duration``: length of the replay in s (the longer segment's); ``step``: the
    simulator's time step, what one scrub moves by."""

    duration: float
    step: float = 0.25
    speed: float = 1.0
    loop: bool = False
    playing: bool = True
    position: float = 0.0

    def __post_init__(self) -> None:
        if not self.duration >= 0:
            raise ValueError(f"duration must be >= 0 s, got {self.duration!r}")
        if not self.step > 0:
            raise ValueError(f"step must be > 0 s, got {self.step!r}")
        self.set_speed(self.speed)

    def set_speed(self, speed: float) -> None:
        if speed not in SPEEDS:
            raise ValueError(f"speed must be one of {SPEEDS}, got {speed!r}")
        self.speed = float(speed)

    def advance(self, wall_seconds: float) -> bool:
        """Move on by ``wall_seconds`` of real time; True if the position changed.

        At the end it stops (``playing`` False), or wraps to the start with ``loop``.
        """
        if not self.playing or wall_seconds <= 0:
            return False
        before = self.position
        pos = self.position + wall_seconds * self.speed
        if pos >= self.duration:
            if self.loop and self.duration > 0:
                pos %= self.duration
            else:
                pos = self.duration
                self.playing = False
        self.position = pos
        return pos != before

    def toggle(self) -> None:
        """Play/pause; playing from the very end starts again."""
        if not self.playing and self.position >= self.duration:
            self.position = 0.0
        self.playing = not self.playing

    def restart(self) -> None:
        self.position = 0.0
        self.playing = True

    def seek(self, position: float) -> None:
        self.position = min(max(float(position), 0.0), self.duration)

    def scrub(self, steps: int) -> None:
        """Move by ``steps`` time steps (negative: back), pausing the replay, onto the grid."""
        self.playing = False
        k = round(self.position / self.step) + steps
        self.seek(k * self.step)
