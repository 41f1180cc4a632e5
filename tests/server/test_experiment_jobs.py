"""``fapl experiment paper --url``: the experiment's runs as ``experiment-run`` jobs of a
real service. Two real workers run a baseline's and FAPL's runs of the tiny experiment:
the same numbers as in this process, bit for bit, so the same report; a failed run fails the command with its reason, the same command
again reuses the queued jobs (none twice) and Ctrl-C leaves them queued; a worker that
cannot reach the experiment directory refuses the job, saying so."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time

import pytest
import torch
from conftest import REPO, Lines

from fapl.cli import main
from server.client import ApiClient
from trainer.experiment import jobs as experiment_jobs
from trainer.experiment.jobs import KIND
from trainer.experiment.paper import METHODS
from trainer.worker import run_job

V = "/api/v1"


@pytest.fixture(autouse=True)
def _threads():
    before = torch.get_num_threads()
    yield
    torch.set_num_threads(before)


def _argv(out, *extra: str) -> list[str]:
    return ["experiment", "paper", "--budget", "tiny", "--out", str(out), "--humans", "2", *extra]


def _ours(c) -> list[dict]:
    return [j for j in c.get(f"{V}/jobs", params={"limit": 1000}).json() if j["kind"] == KIND]


def _tables(md: str) -> str:
    """report.md's Table 1, Fig. 5 and the claims on them: every number of its tables."""
    return md.split("## Table 1", 1)[1].split("## Learning curves", 1)[0]


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)  # the queue: the next test
def test_two_workers_run_the_runs_and_the_report_is_the_in_process_one(
    service, tmp_path, capsys, monkeypatch
):
    s, c, token_file = service
    monkeypatch.setattr(experiment_jobs, "POLL_S", 0.5)
    workers = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "fapl",
                "worker",
                "--url",
                s.base_url,
                "--token-file",
                str(token_file),
                "--runs-dir",
                str(tmp_path / "jobs"),
                "--poll",
                "0.2",
                "--name",
                name,
                "--kind",
                KIND,
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=REPO,
        )  # fmt: skip
        for name in ("w1", "w2")
    ]
    logs = [Lines(w) for w in workers]
    out = tmp_path / "exp"
    try:
        # the whole experiment in this process (meanwhile the workers start), then a
        # baseline's and FAPL's runs again as jobs (each job is a process of its own that
        # imports PyTorch: the other runs are kept, to keep this test short)
        assert main(_argv(out)) == 0
        local = json.loads((out / "results.json").read_text())["runs"]
        local_md = (out / "report.md").read_text()
        again = ("sarl-2", "fapl-2")
        for name in again:
            shutil.rmtree(out / "runs" / name)
        for log in logs:  # both poll before the first job is there: both get one
            log.wait_for("polling", timeout=120)
        capsys.readouterr()
        url = ["--url", s.base_url, "--token-file", str(token_file)]
        assert main(_argv(out, *url)) == 0
    finally:
        for w in workers:
            w.terminate()
        for w in workers:
            w.wait(timeout=60)
    said = capsys.readouterr().out
    assert said.count("finished earlier, skipped") == len(METHODS) - len(again)
    ours = _ours(c)
    assert len(ours) == len(again) and {j["status"] for j in ours} == {"done"}, ours
    assert {j["worker"] for j in ours} == {"w1", "w2"}, [log.text() for log in logs]
    for j in ours:
        name = f"{j['config']['method']}-{j['config']['humans']}"
        assert f"{name}: done on {j['worker']} (job {j['id']})" in said, said
        assert j["message"].endswith(str(out.resolve() / "runs" / name / "run.json"))
    n = len(METHODS)
    assert f"jobs: {n - len(again)}/{n} done" in said and "-2 running on w" in said

    # as jobs, the same numbers bit for bit, so the same report
    remote = json.loads((out / "results.json").read_text())["runs"]
    assert sorted(remote) == sorted(local) == sorted(f"{m}-2" for m in METHODS)
    for name in again:
        assert remote[name]["job"]["worker"] in ("w1", "w2")
        for key in ("metrics", "intervals", "learning_curve", "config", "test_cases"):
            assert remote[name][key] == local[name][key], (name, key)
    md = (out / "report.md").read_text()
    assert _tables(md) == _tables(local_md)
    assert f"jobs of the service at {s.base_url}" in md and "w1: " in md and "w2: " in md

    # again: every run is finished, nothing is submitted
    capsys.readouterr()
    assert main(_argv(out, *url)) == 0
    assert capsys.readouterr().out.count("finished earlier, skipped") == len(METHODS)
    assert len(_ours(c)) == len(again)


@pytest.mark.parametrize(
    "db_url", ["sqlite", pytest.param("postgresql", marks=pytest.mark.postgres)], indirect=True
)
def test_a_failed_run_fails_the_command_and_the_same_command_reuses_the_queued_jobs(
    service, tmp_path, capsys, monkeypatch
):
    s, c, _ = service
    monkeypatch.setattr(experiment_jobs, "POLL_S", 0.2)
    out = tmp_path / "exp"
    argv = _argv(out, "--url", s.base_url)
    monkeypatch.delenv("FAPL_TOKEN", raising=False)
    assert main(argv) == 2
    assert "needs an operator token" in capsys.readouterr().err
    monkeypatch.setenv("FAPL_TOKEN", s.admin_token)  # the env convention of the other commands

    with ApiClient(s.base_url, s.admin_token) as api:

        def worker_runs_one(name: str) -> str:
            """A worker (this process: run_job as fapl worker runs it) claims one job."""
            while (job := api.claim_job(name, kind=KIND, lease_s=10)) is None:
                time.sleep(0.1)
            return run_job(api, job, tmp_path / "jobs", lease_s=10, heartbeat_s=1)

        # a worker that cannot reach a job's experiment directory refuses the job, saying so
        config = {"experiment": "e", "dir": str(tmp_path / "elsewhere"), "budget": "tiny"}
        config |= {"seed": 0, "method": "orca", "humans": 2}
        lost = api.create_job(KIND, config)
        assert worker_runs_one("w0") == "failed"
        message = api.get_job(lost.id).message
        assert f"cannot reach {tmp_path / 'elsewhere'}" in message
        assert "same path" in message and "shared filesystem" in message
        bad = api.create_job(KIND, {**config, "method": "nope"})
        assert worker_runs_one("w0") == "failed"
        assert "bad config: method 'nope'" in api.get_job(bad.id).message

        # the first run's directory cannot be made: its job fails, so does the command
        (out / "runs").mkdir(parents=True)
        (out / "runs" / "orca-2").write_text("")
        played = threading.Thread(target=worker_runs_one, args=("w1",))
        played.start()
        try:
            assert main(argv) == 1
        finally:
            played.join(timeout=60)
        err = capsys.readouterr().err
        failed = [j for j in _ours(c) if j["status"] == "failed" and j["id"] > bad.id]
        assert len(failed) == 1 and failed[0]["config"]["method"] == "orca", failed
        assert f"run orca-2: job {failed[0]['id']} failed on worker w1: " in err, err
        assert "cannot create the run directory" in err and "run the same command again" in err
        queued = [j for j in _ours(c) if j["status"] == "queued"]
        assert len(queued) == len(METHODS) - 1  # the other runs' jobs stay

        # fixed, the same command again: the failed run is submitted again, the queued jobs
        # reused; Ctrl-C while it waits leaves them all queued and says how to continue
        (out / "runs" / "orca-2").unlink()

        def ctrl_c(seconds: float) -> None:
            raise KeyboardInterrupt

        monkeypatch.setattr(experiment_jobs, "_sleep", ctrl_c)
        assert main(argv) == 130
        said = capsys.readouterr()
        assert said.out.count("reusing job") == len(METHODS) - 1
        assert "orca-2: submitted as job" in said.out
        assert "stopped waiting" in said.err and "run the same command again" in said.err
        now = _ours(c)
        assert len(now) == 2 + 1 + len(METHODS)  # refused, failed, one job per run
        assert len([j for j in now if j["status"] == "queued"]) == len(METHODS)
        assert not (out / "report.md").exists()
