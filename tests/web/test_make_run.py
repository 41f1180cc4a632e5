"""`fapl run` (= make run) starts the API and the web UI and prints links that work."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from webfixtures import *  # noqa: F403  (the fixtures: see webfixtures.py)

REPO = Path(__file__).resolve().parents[2]


def start_fapl_run(tmp_path, log_name: str, *extra: str, runs: str = "runs"):
    """``fapl run`` on free ports in ``tmp_path/runs``; returns the process, its log and the
    log's text once the API listens."""
    log = tmp_path / log_name
    with open(log, "w") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "fapl", "run", "--dir", str(tmp_path / runs),
             "--api-port", "0", "--episodes", "1", *extra],
            cwd=REPO, stdout=out, stderr=subprocess.STDOUT,
        )  # fmt: skip
    deadline = time.monotonic() + 240
    while not re.search(r"listening on (\S+)", text := log.read_text()):
        assert proc.poll() is None and time.monotonic() < deadline, text
        time.sleep(0.2)
    return proc, log, text


def stop(proc, log) -> None:
    proc.send_signal(signal.SIGINT)  # Ctrl-C
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    assert proc.returncode in (0, 130), log.read_text()[-2000:]


def test_fapl_run_serves_the_ui_and_prints_a_rater_and_an_admin_link(tmp_path, pages_in):
    proc, log, text = start_fapl_run(tmp_path, "run.log")
    try:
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

        # The embedded default runs the jobs operators launch: fapl run's local worker.
        token = (tmp_path / "runs" / "admin-token").read_text().strip()
        headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
        tiny = {"humans": 2, "episodes": 2, "num_envs": 2, "demos": 1, "learning_starts": 0,
                "buffer_capacity": 2000, "batch_size": 16, "eval_every": 0,
                "tensorboard": False, "sac": {"hidden_sizes": [16, 16]}}  # fmt: skip
        body = json.dumps({"kind": "sac", "config": tiny}).encode()
        request = urllib.request.Request(api + "/api/v1/jobs", body, headers, method="POST")
        job = json.loads(urllib.request.urlopen(request).read())
        deadline = time.monotonic() + 180
        while job["status"] in ("queued", "running"):
            assert time.monotonic() < deadline, (
                job,
                (tmp_path / "runs" / "worker.log").read_text(),
            )
            time.sleep(0.5)
            request = urllib.request.Request(f"{api}/api/v1/jobs/{job['id']}", headers=headers)
            job = json.loads(urllib.request.urlopen(request).read())
        assert job["status"] == "done", (job, (tmp_path / "runs" / "worker.log").read_text())
        assert (tmp_path / "runs" / "jobs" / f"job-{job['id']}" / "summary.json").is_file()
    finally:
        stop(proc, log)
    assert "trainer worker started" in log.read_text()

    # With --synthetic 1 a synthetic rater labels the demo pairs through the API. (A run of
    # its own, in a fresh directory: in the first it would label every pair before the
    # browser's rater had one to see, and the browsers hold the first run's few pairs.)
    proc, log, text = start_fapl_run(tmp_path, "run2.log", "--synthetic", "1", runs="runs2")
    try:
        api = re.search(r"listening on (\S+)", text).group(1)
        token = (tmp_path / "runs2" / "admin-token").read_text().strip()
        headers = {"Authorization": f"Bearer {token}"}
        request = urllib.request.Request(f"{api}/api/v1/judgements", headers=headers)
        deadline = time.monotonic() + 90
        while not json.loads(urllib.request.urlopen(request).read())["judgements"]:
            assert time.monotonic() < deadline, (tmp_path / "runs2" / "raters.log").read_text()
            time.sleep(0.5)
        assert "1 synthetic raters labelling" in log.read_text()
    finally:
        stop(proc, log)
    # fapl run stopped its worker: no `fapl worker` of this run directory is left behind
    left = subprocess.run(["pgrep", "-f", f"fapl (worker|rate) .*{tmp_path}"], capture_output=True)
    assert left.returncode == 1, left  # 1: nothing matched (2 would be a bad pattern)
