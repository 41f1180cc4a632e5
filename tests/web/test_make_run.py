"""`fapl run` (= make run) starts the API and the web UI and prints links that work."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from webfixtures import *  # noqa: F403  (the fixtures: see webfixtures.py)

REPO = Path(__file__).resolve().parents[2]


def test_fapl_run_serves_the_ui_and_prints_a_rater_and_an_admin_link(tmp_path, pages_in):
    log = tmp_path / "run.log"
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "fapl",
                "run",
                "--dir",
                str(tmp_path / "runs"),
                "--api-port",
                "0",
                "--episodes",
                "1",
            ],
            cwd=REPO,
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        deadline = time.monotonic() + 240
        while not re.search(r"listening on (\S+)", text := log.read_text()):
            assert proc.poll() is None and time.monotonic() < deadline, text
            time.sleep(0.2)
        api = re.search(r"listening on (\S+)", text).group(1)
        rater = re.search(r"rater link: (\S+)", text).group(1)
        admin = re.search(r"admin link: (\S+)", text).group(1)
        ui = rater.split("/#")[0]
        assert admin.startswith(ui + "/#token=fapl_")
        assert (tmp_path / "runs" / "rater-token").read_text().strip() in rater
        # GET / on the API points to the UI; /healthz reports both.
        home = urllib.request.urlopen(api + "/").read().decode()
        assert f"Label in the browser (the web UI; open your invite link): {ui}" in home
        health = urllib.request.urlopen(api + "/healthz").read().decode()
        assert '"ui":{"url":"' + ui + '","status":"ok"}' in health.replace(" ", "")
        pages = pages_in(ui)
        page = pages.open(rater.split("#token=")[1])  # = the rater link, in a fresh context
        page.wait_for_function("() => /Pair \\d+ —/.test(document.body.innerText)", timeout=30_000)
        assert "Signed in as rater" in page.inner_text("body")
        boss = pages.open(None)  # signed out, then the admin link pasted into the same tab
        boss.wait_for_function("() => document.body.innerText.includes('invite')")
        boss.goto(admin)
        boss.wait_for_function("() => document.body.innerText.includes('Admin')", timeout=30_000)
        assert "Signed in as admin (admin)" in boss.inner_text("body")
    finally:
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.returncode in (0, 130), log.read_text()[-2000:]
