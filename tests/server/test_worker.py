"""``fapl worker`` end to end: a real service, a real worker process, a real (tiny) training
run. The job is claimed, its lease renewed with progress, it finishes as done; a bad config
fails the job with the field's name; cancel stops the child at its next heartbeat, with a
checkpoint it resumes from."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest
from conftest import REPO

V = "/api/v1"
TINY = {
    "humans": 2,
    "episodes": 6,
    "num_envs": 2,
    "demos": 2,
    "learning_starts": 0,
    "buffer_capacity": 5_000,
    "batch_size": 32,
    "updates_per_step": 0.25,
    "eval_every": 6,
    "eval_episodes": 2,
    "tensorboard": False,
    "sac": {"hidden_sizes": [32, 32]},
}


def worker(base_url: str, token_file, runs, *extra: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "fapl", "worker", "--url", base_url, "--token-file",
         str(token_file), "--runs-dir", str(runs), "--poll", "0.5", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=REPO,
    )  # fmt: skip


def wait_for(client, job_id, statuses, timeout=180):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = client.get(f"{V}/jobs/{job_id}").json()
        if job["status"] in statuses:
            return job
        time.sleep(0.5)
    raise AssertionError(f"job {job_id} never became {statuses}: {job}")


@pytest.mark.parametrize(
    "db_url", [pytest.param("postgresql", marks=pytest.mark.postgres)], indirect=True
)  # SQLite: fapl run's local worker runs the demo job in test_make_run
def test_a_worker_runs_a_queued_job_to_done_and_fails_a_bad_one(service, tmp_path):
    s, c, token_file = service
    good = c.post(f"{V}/jobs", json={"kind": "sac", "config": TINY}).json()
    bad = c.post(f"{V}/jobs", json={"kind": "sac", "config": {"humans": -3}}).json()
    runs = tmp_path / "runs"
    # --heartbeat 1: the test sees progress reported while the job runs.
    proc = worker(s.base_url, token_file, runs, "--once", "--lease", "10", "--heartbeat", "1")
    out, _ = proc.communicate(timeout=240)
    assert proc.returncode == 0, out
    job = c.get(f"{V}/jobs/{good['id']}").json()
    assert job["status"] == "done", (job, out)
    assert job["attempt"] == 1 and job["progress"] == 1.0 and job["lease_expires_at"] is None
    assert "trained 6 episodes" in job["message"]
    assert (runs / f"job-{good['id']}" / "checkpoint").is_dir()
    assert (runs / f"job-{good['id']}" / "summary.json").is_file()
    # the run's evaluation became its learning curves in the service (the operators' plots)
    points = c.get(f"{V}/runs/{good['id']}/metrics").json()["points"]
    names = {p["name"] for p in points}
    assert {"success_rate", "discomfort_frequency", "collision_rate"} <= names, points
    assert len(points) == len({(p["name"], p["step"]) for p in points})  # each once

    proc = worker(s.base_url, token_file, runs, "--once")
    out, _ = proc.communicate(timeout=120)
    failed = c.get(f"{V}/jobs/{bad['id']}").json()
    assert failed["status"] == "failed" and "humans" in failed["message"], (failed, out)

    proc = worker(s.base_url, token_file, runs, "--once")
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0 and "no job waiting" in out


TINY_APL = {
    "humans": 2,
    "episodes": 6,
    "num_envs": 2,
    "learning_starts": 64,
    "buffer_capacity": 5_000,
    "batch_size": 32,
    "updates_per_step": 0.25,
    "eval_every": 0,
    "tensorboard": False,
    "sac": {"hidden_sizes": [32, 32]},
    "labels": 10,
    "labels_per_round": 5,
    "round_every": 100,
    "segment_length": 10,
    "reward_hidden": 16,
    "reward_epochs": 5,
    "heldout_segments": 0,
}


# SQLite only: the worker is an HTTP client, and a preference job on both databases is
# test_service_loop's (the job routes themselves: test_job_leases, on both).
@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_a_worker_runs_an_apl_job_and_fails_one_naming_another_algo(service, tmp_path):
    s, c, token_file = service
    good = c.post(f"{V}/jobs", json={"kind": "apl", "config": TINY_APL}).json()
    bad = c.post(f"{V}/jobs", json={"kind": "fapl", "config": {**TINY, "algo": "sac"}}).json()
    runs = tmp_path / "runs"
    for _ in range(2):
        proc = worker(s.base_url, token_file, runs, "--once")
        out, _ = proc.communicate(timeout=240)
        assert proc.returncode == 0, out
    job = c.get(f"{V}/jobs/{good['id']}").json()
    assert job["status"] == "done", (job, out)
    config = (runs / f"job-{good['id']}" / "config.json").read_text()
    assert '"algo": "apl"' in config and '"reward": "learnt"' in config
    points = c.get(f"{V}/runs/{good['id']}/metrics").json()["points"]
    labels = [p["value"] for p in points if p["name"] == "labels_used"]
    assert labels == [5.0, 10.0], points
    failed = c.get(f"{V}/jobs/{bad['id']}").json()
    assert failed["status"] == "failed" and "algo 'sac'" in failed["message"], failed


def test_the_ui_offers_the_training_kinds_workers_run():
    from trainer.worker import KINDS, TRAINING_KINDS
    from web.operator import JOB_KINDS

    assert JOB_KINDS == TRAINING_KINDS and set(TRAINING_KINDS) < set(KINDS)


@pytest.mark.parametrize("rater", ["service", "synthetic"])
def test_the_launch_forms_defaults_make_a_config_a_worker_accepts(rater):
    from trainer.config import TrainConfig
    from web.operator import JOB_KINDS, job_config

    for kind in JOB_KINDS:
        config = job_config(
            kind, preset="fapl", humans=5, episodes=2000, seed=0, reward="handcrafted",
            demos=100, rater=rater, labels=500, exploration=300,
        )  # fmt: skip
        if config.get("rater") == "service":  # what the worker fills in
            config.update(service_url="http://x", service_run=1, service_store="/x")
        cfg = TrainConfig.from_dict(config)
        assert cfg.algo == kind


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)  # leases on both: test_job_leases
def test_cancel_stops_the_training_child_with_a_checkpoint_it_resumes_from(service, tmp_path):
    """Cancel: the next heartbeat answers stop, the child writes a checkpoint at the end of
    its step and exits; the checkpoint loads and a run resumed from it trains on."""
    from trainer.checkpoint import has_checkpoint, read_meta
    from trainer.config import TrainConfig
    from trainer.train import load_agent, train

    s, c, token_file = service
    long = {**TINY, "episodes": 100_000, "eval_every": 0, "progress_every": 0.5}
    job = c.post(f"{V}/jobs", json={"kind": "sac", "config": long}).json()
    runs = tmp_path / "runs"
    proc = worker(s.base_url, token_file, runs, "--lease", "10", "--heartbeat", "1")
    try:
        read_until(proc, " eta ", timeout=300)  # a summary line: the child is training
        assert c.post(f"{V}/jobs/{job['id']}/cancel").json()["status"] == "cancelled"
        out = "".join(read_until(proc, f"job {job['id']}: cancelled", timeout=60))
        assert c.get(f"{V}/jobs/{job['id']}").json()["status"] == "cancelled"
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    assert proc.returncode == 0
    run = runs / f"job-{job['id']}"
    assert has_checkpoint(run), out
    log = (run / "train.log").read_text()
    assert "SIGTERM: training stopped, checkpoint in" in log, log  # the one SIGTERM wrote it
    assert "Traceback" not in log, log  # a clean stop
    counters = read_meta(run)["counters"]
    assert counters["global_step"] > 0, counters
    load_agent(run)  # the agent loads
    cfg = TrainConfig.from_saved(read_meta(run)["config"])
    assert cfg.out == str(run) and cfg.episodes == 100_000
    resumed = train(cfg.replace(episodes=counters["episodes"] + 2, progress=False), resume=True)
    assert resumed.episodes >= counters["episodes"] + 2
    assert resumed.global_step > counters["global_step"]


def read_until(proc, needle, timeout=120):
    """Lines of ``proc``'s output up to one containing ``needle``."""
    deadline, lines = time.monotonic() + timeout, []
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            break
        lines.append(line)
        if needle in line:
            return lines
    raise AssertionError(f"no {needle!r} in:\n" + "".join(lines))


# SQLite only: the lease and takeover rules themselves run on PostgreSQL in test_job_leases.
@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_kill_9_of_a_worker_is_resumed_by_another_to_the_uninterrupted_result(service, tmp_path):
    """The dead worker's child checkpoints on its way down; the job's lease runs out, a
    second worker takes it over, resumes from that checkpoint and ends exactly where an
    uninterrupted run of the same config ends."""
    import signal

    import torch

    from trainer.config import TrainConfig
    from trainer.train import load_agent, train

    s, c, token_file = service
    config = {**TINY, "episodes": 24, "eval_every": 0, "progress_every": 0.5}
    job = c.post(f"{V}/jobs", json={"kind": "sac", "config": config}).json()
    runs = tmp_path / "runs"
    first = worker(s.base_url, token_file, runs, "--lease", "5", "--heartbeat", "1", "--name", "a")
    try:
        read_until(first, " eta ")  # a summary line: the child is training
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=10)
    finally:
        if first.poll() is None:
            first.kill()
    assert c.get(f"{V}/jobs/{job['id']}").json()["status"] == "running"  # nobody knows yet
    checkpoint = runs / f"job-{job['id']}" / "checkpoint"
    deadline = time.monotonic() + 60
    while not (checkpoint / "agent.pt").exists() and time.monotonic() < deadline:
        time.sleep(0.2)  # the orphaned child got SIGTERM and is writing its checkpoint

    from datetime import UTC, datetime

    expires = datetime.fromisoformat(c.get(f"{V}/jobs/{job['id']}").json()["lease_expires_at"])
    time.sleep(max(0.0, (expires - datetime.now(UTC)).total_seconds()) + 0.5)
    second = worker(s.base_url, token_file, runs, "--once", "--lease", "5", "--name", "b")
    out, _ = second.communicate(timeout=240)
    assert "resuming from its checkpoint" in out, out
    done = c.get(f"{V}/jobs/{job['id']}").json()
    assert done["status"] == "done" and done["worker"] == "b" and done["attempt"] == 2, done

    alone = train(TrainConfig.from_dict({**config, "out": str(tmp_path / "alone")}))
    resumed = load_agent(runs / f"job-{job['id']}")
    reference = load_agent(alone.out)

    def same(a, b, where="agent"):
        if isinstance(a, torch.Tensor):
            assert torch.equal(a, b), where
        elif isinstance(a, dict):
            assert a.keys() == b.keys(), where
            for k in a:
                same(a[k], b[k], f"{where}.{k}")
        elif isinstance(a, list | tuple):
            assert len(a) == len(b), where
            for i, (x, y) in enumerate(zip(a, b, strict=True)):
                same(x, y, f"{where}[{i}]")
        else:
            assert a == b, where

    same(resumed.state_dict(), reference.state_dict())  # parameters, Adam, RNG streams
