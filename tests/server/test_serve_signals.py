"""``fapl serve`` stops on SIGTERM (``docker stop``) with status 0 whenever it comes: also in
the moment between printing its address and uvicorn taking over the signal, where a SIGTERM
once killed it outright or was swallowed, leaving a server running until SIGKILL."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest
from conftest import REPO


@pytest.mark.parametrize("delay", [0.0, 0.05, 0.5])
def test_sigterm_right_after_start_stops_the_server_cleanly(tmp_path, delay):
    (tmp_path / "store").mkdir()
    proc = subprocess.Popen(
        [sys.executable, "-m", "fapl", "serve", "--db", f"sqlite:///{tmp_path / 'db.sqlite3'}",
         "--store", str(tmp_path / "store"), "--host", "127.0.0.1", "--api-port", "0"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            if "listening on" in line:
                break
        time.sleep(delay)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out
