"""Child processes that must not outlive the process that started them."""

from __future__ import annotations

import os
import signal
import threading
import time

__all__ = ["default_sigint", "exit_with_parent"]


def exit_with_parent(poll_s: float = 0.5) -> None:
    """SIGTERM this process once, when the process that started it is gone.

    Polling the parent id rather than ``PR_SET_PDEATHSIG``: that signal comes again each
    time the child is handed to another thread of a dying multi-threaded parent, and a
    second SIGTERM makes a training child stop at once, without its checkpoint. The
    process's own SIGTERM handling decides what stopping means (a checkpoint, a clean exit).
    """
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def default_sigint() -> None:
    """A ``preexec_fn``: the child takes SIGINT as Ctrl-C from a terminal, even when this
    process inherited it ignored (a job a non-interactive shell put in the background)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
