"""fapl.process.exit_with_parent: a child stops once, by SIGTERM, when its parent is killed."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

CHILD = """
import signal, sys, time
from fapl.process import exit_with_parent
got = []
signal.signal(signal.SIGTERM, lambda s, f: got.append(s))
exit_with_parent(poll_s=0.05)
print("ready", flush=True)
deadline = time.monotonic() + 30
while not got and time.monotonic() < deadline:
    time.sleep(0.02)
time.sleep(0.5)  # a second SIGTERM would arrive now: there must be none
with open(sys.argv[1], "w") as f:
    f.write(str(len(got)))
"""

PARENT = """
import subprocess, sys, time
child = subprocess.Popen([sys.executable, "-c", sys.argv[1], sys.argv[2]], stdout=sys.stdout)
print(child.pid, flush=True)
time.sleep(60)
"""


def test_a_child_gets_one_sigterm_when_its_parent_is_killed(tmp_path):
    out = tmp_path / "signals"
    parent = subprocess.Popen(
        [sys.executable, "-c", PARENT, CHILD, str(out)], stdout=subprocess.PIPE, text=True
    )
    assert parent.stdout is not None
    int(parent.stdout.readline())  # the child pid line
    assert parent.stdout.readline().strip() == "ready"
    assert not out.exists()  # the parent lives: nothing happened
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 20
    while not out.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert out.read_text() == "1"
