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

from fapl.process import default_sigint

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
            preexec_fn=default_sigint,  # Ctrl-C as from a terminal, also in a background job
        )  # fmt: skip
    deadline = time.monotonic() + 240
    while not re.search(r"listening on (\S+)", text := log.read_text()):
        assert proc.poll() is None and time.monotonic() < deadline, text
        time.sleep(0.2)
    return proc, log, text


#: A demo job small enough for a test: its first pairs come within seconds.
TINY_DEMO_JOB = {
    "humans": 2, "num_envs": 2, "demos": 2, "exploration_episodes": 2, "temporary_episodes": 1,
    "episodes": 6, "learning_starts": 0, "buffer_capacity": 4000, "batch_size": 16,
    "updates_per_step": 0.25, "eval_every": 0, "tensorboard": False, "segment_length": 10,
    "labels": 4, "labels_per_round": 2, "round_every": 50, "poll_every": 0.2,
    "end_wait": 120,  # the episodes take a second: wait for the rater's first judgements
    "reward_hidden": 16, "reward_epochs": 3, "heldout_segments": 0,
    "sac": {"hidden_sizes": [16, 16]},
}  # fmt: skip


def wait_job(api, headers, job_id, statuses, timeout, root):
    deadline = time.monotonic() + timeout
    while True:
        request = urllib.request.Request(f"{api}/api/v1/jobs/{job_id}", headers=headers)
        job = json.loads(urllib.request.urlopen(request).read())
        if job["status"] in statuses:
            return job
        log = root / "worker.log"
        assert time.monotonic() < deadline, (job, log.read_text() if log.exists() else "")
        time.sleep(0.5)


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

        # The embedded default runs jobs in fapl run's local worker: the demo FAPL job
        # queued on first use is claimed by it.
        token = (tmp_path / "runs" / "admin-token").read_text().strip()
        headers = {"Authorization": f"Bearer {token}"}
        assert re.search(r"queued the demo FAPL job (\d+)", text), text
        job = wait_job(api, headers, 1, ("running",), 120, tmp_path / "runs")
        assert job["kind"] == "fapl" and job["config"]["rater"] == "service"
    finally:
        stop(proc, log)
    assert "trainer worker started" in log.read_text()

    # With --synthetic 1 a synthetic rater labels the demo pairs and the demo FAPL job's
    # (here a tiny one) through the API: the job asks its pairs of the service, gets them
    # judged, refits its reward and finishes. (A run of its own, in a fresh directory: in
    # the first the rater would label every pair before the browser's rater had one.) With
    # --no-ui: the worker, the demo job and the raters run without the web UI too.
    tiny = tmp_path / "tiny.json"
    tiny.write_text(json.dumps(TINY_DEMO_JOB))
    proc, log, text = start_fapl_run(
        tmp_path, "run2.log", "--synthetic", "1", "--demo-job-config", str(tiny), "--no-ui",
        runs="runs2",
    )  # fmt: skip
    assert "web UI on" not in text and "trainer worker started" in text
    try:
        api = re.search(r"listening on (\S+)", text).group(1)
        token = (tmp_path / "runs2" / "admin-token").read_text().strip()
        headers = {"Authorization": f"Bearer {token}"}
        job = wait_job(api, headers, 1, ("done", "failed"), 240, tmp_path / "runs2")
        assert job["status"] == "done", (job, (tmp_path / "runs2" / "worker.log").read_text())
        request = urllib.request.Request(f"{api}/api/v1/judgements?run_id=1", headers=headers)
        judged = json.loads(urllib.request.urlopen(request).read())["judgements"]
        assert judged, (tmp_path / "runs2" / "raters.log").read_text()
        summary = json.loads((tmp_path / "runs2" / "jobs" / "job-1" / "summary.json").read_text())
        assert summary["preference"]["pairs_labelled"] >= 1, summary
        assert "1 synthetic raters labelling" in log.read_text()
    finally:
        stop(proc, log)
    # fapl run stopped its worker: no `fapl worker` of this run directory is left behind
    left = subprocess.run(["pgrep", "-f", f"fapl (worker|rate) .*{tmp_path}"], capture_output=True)
    assert left.returncode == 1, left  # 1: nothing matched (2 would be a bad pattern)
