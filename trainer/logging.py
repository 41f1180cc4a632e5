"""Metric logging for training runs: namespaced keys, a CSV file, TensorBoard, progress.

Every metric has a namespaced key ``<namespace>/<name>``; the namespaces are

- ``charts/``: what the run did (episode returns and outcomes, evaluation results,
  buffer sizes, speed);
- ``losses/``: what the optimiser saw (critic and actor losses, temperature, Q values).

The full list of keys the trainer writes is in ``docs/trainer.md``. Keys whose values
depend on the wall clock (:data:`WALL_CLOCK_KEYS`) are the only ones that differ between
two runs with the same seed.

Files written into the run directory:

- ``metrics.csv``: long format, one row per logged value, columns ``step,key,value``
  (``step`` = environment steps taken so far, summed over the vector env's worlds);
  values are written with ``repr`` so they round-trip exactly.
- ``tb/``: TensorBoard event files (``tensorboard --logdir DIR/tb``).

Resuming: :meth:`MetricLogger.state` returns the CSV byte offset and the step of the
latest checkpoint; a logger built with ``resume_from=`` that state truncates rows written
after the checkpoint (so a resumed run's CSV equals an uninterrupted run's) and asks
TensorBoard to purge events from that step on.
"""

from __future__ import annotations

import csv
import math
import os
import re
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TextIO

__all__ = ["NAMESPACES", "WALL_CLOCK_KEYS", "MetricLogger", "ProgressBar", "read_metrics"]

#: The allowed first components of a metric key.
NAMESPACES = ("charts", "losses")
#: Keys whose value depends on the wall clock (not reproducible across runs).
WALL_CLOCK_KEYS = frozenset(
    {
        "charts/SPS",
        "charts/episodes_per_s",
        "charts/updates_per_s",
        "charts/pref_fit_s",
        "charts/pref_relabel_s",
        "charts/pref_relabel_share",
        "charts/pref_wait_s",
    }
)

_KEY = re.compile(r"^(?P<ns>[a-z]+)/[A-Za-z0-9_./-]+$")


def check_key(key: str) -> str:
    """Return ``key`` if it is ``<namespace>/<name>`` with a known namespace, else raise."""
    m = _KEY.match(key) if isinstance(key, str) else None
    if m is None or m.group("ns") not in NAMESPACES:
        raise ValueError(
            f"metric key {key!r} must look like '<namespace>/<name>' with namespace in {NAMESPACES}"
        )
    return key


class MetricLogger:
    """Write scalar metrics to ``out_dir/metrics.csv`` and (optionally) TensorBoard.

    Args:
        out_dir: the run directory (created if missing).
        tensorboard: also write TensorBoard events under ``out_dir/tb``.
        resume_from: a :meth:`state` dict saved with a checkpoint; rows logged after it
            are removed from the CSV and TensorBoard purges events with ``step >=`` its step.
    """

    CSV_NAME = "metrics.csv"

    def __init__(
        self,
        out_dir: str | os.PathLike[str],
        *,
        tensorboard: bool = True,
        resume_from: Mapping[str, Any] | None = None,
    ) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.out_dir / self.CSV_NAME
        purge_step = None
        if resume_from is not None:
            offset = int(resume_from["csv_offset"])
            if not self.csv_path.exists() or self.csv_path.stat().st_size < offset:
                raise ValueError(
                    f"cannot resume logging: {self.csv_path} is missing or shorter than the "
                    f"{offset} bytes the checkpoint recorded"
                )
            with open(self.csv_path, "r+b") as f:
                f.truncate(offset)
            self._file = open(self.csv_path, "a", newline="", encoding="utf-8")  # noqa: SIM115 (closed by close())
            purge_step = int(resume_from["step"]) + 1
        else:
            self._file = open(self.csv_path, "w", newline="", encoding="utf-8")  # noqa: SIM115 (closed by close())
            self._file.write("step,key,value\n")
        self._csv = csv.writer(self._file, lineterminator="\n")
        self._last_step = -1
        self._tb = None
        if tensorboard:
            # Imported here: tensorboard pulls in a lot and is optional for tests/tools.
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(self.out_dir / "tb"), purge_step=purge_step)

    def log(self, key: str, value: float, step: int) -> None:
        """Record one scalar ``value`` under ``key`` at environment step ``step``."""
        check_key(key)
        v = float(value)
        step = int(step)
        self._csv.writerow([step, key, repr(v)])
        self._last_step = max(self._last_step, step)
        if self._tb is not None and math.isfinite(v):
            self._tb.add_scalar(key, v, step)

    def log_dict(self, metrics: Mapping[str, float], step: int) -> None:
        """Record every ``key: value`` of ``metrics`` at ``step`` (in sorted key order)."""
        for key in sorted(metrics):
            self.log(key, metrics[key], step)

    def state(self, step: int) -> dict[str, int]:
        """Flush and return what a checkpoint needs to resume logging at ``step``."""
        self.flush()
        return {"csv_offset": self._file.tell(), "step": int(step)}

    def flush(self) -> None:
        self._file.flush()
        if self._tb is not None:
            self._tb.flush()

    def close(self) -> None:
        if self._file.closed:
            return
        self.flush()
        self._file.close()
        if self._tb is not None:
            self._tb.close()

    def __enter__(self) -> MetricLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_metrics(path: str | os.PathLike[str]) -> list[tuple[int, str, float]]:
    """Read a ``metrics.csv`` (or the run directory holding it) as ``(step, key, value)`` rows."""
    p = Path(path)
    if p.is_dir():
        p = p / MetricLogger.CSV_NAME
    with open(p, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader)
        if header != ["step", "key", "value"]:
            raise ValueError(f"{p} is not a metrics file: header {header!r}")
        return [(int(s), k, float(v)) for s, k, v in reader]


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class ProgressBar:
    """Progress over episodes on ``file`` (stderr): a tqdm bar, or summary lines.

    On a terminal (``mode="bar"``; the default when ``file`` is a tty) a tqdm bar shows
    episodes/s and the success rates. Otherwise (``mode="lines"``: a log file, a job runner,
    a pipe) no carriage returns are written: one summary line every ``interval`` seconds
    (0: at every update), and a last one at :meth:`close`::

        episodes 120/2000  success 0.41 (last 100)  eval 0.35  eps/s 1.3  elapsed 0:01:32  eta 0:24:10

    The rate (episodes/s) and the ETA are over the last :attr:`RATE_LINES` summary lines
    (at 30 s: the last five minutes). ``update(n, success=..., eval_success=...)`` advances by ``n`` finished episodes;
    ``success`` is the rolling training success rate (over ``window`` episodes),
    ``eval_success`` the latest evaluation's. :meth:`announce` prints a line (a phase
    starting, an evaluation's result) without breaking the bar. Disabled (a no-op) when
    ``enabled`` is False. ``clock`` is the time source (seconds), for tests.
    """

    RATE_LINES = 10

    def __init__(
        self,
        total: int,
        initial: int = 0,
        *,
        enabled: bool = True,
        mode: str | None = None,
        interval: float = 30.0,
        window: int = 100,
        file: TextIO | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.enabled = enabled
        self._file = file if file is not None else sys.stderr
        if mode is None:
            isatty = getattr(self._file, "isatty", None)
            mode = "bar" if isatty is not None and isatty() else "lines"
        if mode not in ("bar", "lines"):
            raise ValueError(f"ProgressBar mode must be 'bar' or 'lines', got {mode!r}")
        self.mode = mode
        self.total = int(total)
        self.interval = float(interval)
        self.window = int(window)
        self._clock = clock
        self._success: float | None = None
        self._eval: float | None = None
        self._bar: Any = None
        self._postfix: dict[str, str] = {}
        self.initial = self.n = self._printed_n = int(initial)
        self._start = self._last_line = clock()
        # (time, episodes) at the start and at the latest lines: the rate (and the ETA) is
        # over the last RATE_LINES lines, so a fast warm-up does not flatter it for long.
        self._marks: deque[tuple[float, int]] = deque([(self._start, self.n)], self.RATE_LINES)

    def start(self, initial: int | None = None) -> None:
        """(Re)start counting from ``initial`` finished episodes: the clock of the rate and
        the ETA restarts here (else it runs from construction), and on a terminal the bar
        appears (else at the first :meth:`update`), below the lines announced so far."""
        if initial is not None:
            self.initial = self.n = self._printed_n = int(initial)
        self._start = self._last_line = self._clock()
        self._marks = deque([(self._start, self.n)], self.RATE_LINES)
        self._open_bar()

    def _open_bar(self) -> None:
        if self.enabled and self.mode == "bar" and self._bar is None:
            from tqdm import tqdm

            self._bar = tqdm(
                total=self.total,
                initial=self.initial,
                unit="ep",
                dynamic_ncols=True,
                smoothing=0.1,
                file=self._file,
            )

    def update(
        self, n: int, *, success: float | None = None, eval_success: float | None = None
    ) -> None:
        self._open_bar()
        self.n += int(n)
        if success is not None:
            self._success = success
        if eval_success is not None:
            self._eval = eval_success
        if not self.enabled:
            return
        if self._bar is not None:
            if success is not None:
                self._postfix["success"] = f"{success:.2f}"
            if eval_success is not None:
                self._postfix["eval_success"] = f"{eval_success:.2f}"
            self._bar.set_postfix(self._postfix, refresh=False)
            self._bar.update(n)
            return
        now = self._clock()
        if now - self._last_line >= self.interval:
            self._line(now)

    def summary(self, now: float | None = None) -> str:
        """The summary line for the progress so far."""
        now = self._clock() if now is None else now
        elapsed = max(now - self._start, 0.0)
        since, n_since = self._marks[0]
        done = self.n - n_since
        parts = [f"episodes {self.n}/{self.total}"]
        if self._success is not None:
            parts.append(f"success {self._success:.2f} (last {min(self.n, self.window)})")
        if self._eval is not None:
            parts.append(f"eval {self._eval:.2f}")
        rate = done / (now - since) if now > since and done > 0 else None
        if rate is None:
            parts.append("eps/s -")
        else:
            parts.append(f"eps/s {rate:.2f}" if rate < 10 else f"eps/s {rate:.0f}")
        parts.append(f"elapsed {_clock(elapsed)}")
        if rate is not None:
            parts.append(f"eta {_clock(max(self.total - self.n, 0) / rate)}")
        return "  ".join(parts)

    def _line(self, now: float) -> None:
        self._write(self.summary(now))
        self._marks.append((now, self.n))
        self._last_line = now
        self._printed_n = self.n

    def _write(self, text: str) -> None:
        print(text, file=self._file, flush=True)

    def announce(self, message: str) -> None:
        """Print ``message`` on a line of its own (above the bar on a terminal)."""
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.write(message, file=self._file)
        else:
            self._write(message)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.enabled and self.mode == "lines" and self.n != self._printed_n:
            self._line(self._clock())
            self.enabled = False
