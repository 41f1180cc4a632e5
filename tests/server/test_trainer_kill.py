"""Kill -9 the trainer mid-round: the resumed run is the uninterrupted one (issue 11, "proof
that nothing is lost").

Two FAPL jobs with the same config (``wait_for_rounds``: nothing moves while a round is
out, so a run depends on the judgements only) through one real ``fapl serve``, two
deterministic ``fapl rate`` raters judging both. Job "killed": once its second round is
out and judged in part, its training process and then its worker are killed with SIGKILL
(no checkpoint of their own: the training process is gone before its worker's death could
make it write one), and a second worker resumes the job from the checkpoint the run wrote
when it asked the round, once the lease has run out. Job "whole" runs uninterrupted
beside it. Checked: every judgement the resumed run used is the service's, once, in id
order, none skipped up to its cursor; no segment or query was registered twice; the final
checkpoints' buffers (EB and B, every column), reward model and SAC agent are the same bit
for bit.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from conftest import REPO
from loop_checks import TINY_FAPL, run_judgements
from test_worker import V, wait_for, worker

from fapl.process import default_sigint
from trainer.checkpoint import load_checkpoint

#: Checkpoints only where the run writes them itself for its rounds (and at its end).
CONFIG = {**TINY_FAPL, "wait_for_rounds": True, "checkpoint_every": 0, "checkpoint_minutes": 0}


def _log(runs, job) -> str:
    path = runs / f"job-{job['id']}" / "train.log"
    return path.read_text() if path.exists() else ""


def _same(a, b, where=""):
    """Nested state dicts of tensors / arrays / numbers equal bit for bit."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    elif isinstance(a, np.ndarray):
        np.testing.assert_array_equal(a, b, err_msg=where)
    else:
        assert a == b, where


# SQLite only: the resume does not depend on the database; PostgreSQL's takeover of a FAPL
# job mid-round (procrastinate's queue) is test_deployment's
@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)
def test_a_trainer_killed_mid_round_resumes_into_the_uninterrupted_run(service, tmp_path):
    s, c, token_file = service
    killed = c.post(f"{V}/jobs", json={"kind": "fapl", "config": CONFIG}).json()
    whole = c.post(f"{V}/jobs", json={"kind": "fapl", "config": CONFIG}).json()
    runs = tmp_path / "runs"
    store = ("--store", str(tmp_path / "store"), "--heartbeat", "1")
    # the lease: short for the worker killed (its job is taken over once it has run out),
    # long for the others, which keep theirs on a busy machine
    short, long = ("--lease", "10"), ("--lease", "60")
    # --think-ms: a round takes seconds to judge, so the kill comes while it is out
    raters = subprocess.Popen(
        [sys.executable, "-m", "fapl", "rate", "--url", s.base_url, "--token-file",
         str(token_file), "--synthetic", "2", "--poll", "0.2", "--think-ms", "700"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
        preexec_fn=default_sigint,
    )  # fmt: skip
    first = worker(s.base_url, token_file, runs, *store, *short, "--name", "a")
    procs = [first]
    try:
        while "training process" not in _log(runs, killed):  # the oldest job is a's
            assert first.poll() is None, "worker a stopped"
            time.sleep(0.2)
        procs.append(worker(s.base_url, token_file, runs, *store, *long, "--name", "w"))
        deadline = time.monotonic() + 120
        while True:  # the second round asked, its checkpoint written, a judgement of it given
            log = _log(runs, killed)
            asked = log.split("asked 4 pairs (8/8 labels)", 1)
            if (
                len(asked) == 2
                and "checkpoint:" in asked[1]
                and len(run_judgements(c, killed["id"])) > 8
            ):
                break
            assert time.monotonic() < deadline and first.poll() is None, log
            time.sleep(0.1)
        status = c.get(f"{V}/runs/{killed['id']}/status").json()
        assert status["queries"].get("open"), status  # mid-round: pairs still being judged
        child = int(re.search(r"training process (\d+) holds", log).group(1))
        os.kill(child, signal.SIGKILL)
        first.send_signal(signal.SIGKILL)
        first.wait(timeout=10)
        at_kill = load_checkpoint(runs / f"job-{killed['id']}").state["reward"]
        assert at_kill["pending"] and at_kill["rounds"] == 1, "the checkpoint of round 2 asked"
        assert at_kill["source"]["cursor"] > 0  # round 1's judgements: not to be read again
        procs.append(worker(s.base_url, token_file, runs, *store, *long, "--name", "b"))
        done = {
            j["id"]: wait_for(c, j["id"], {"done", "failed"}, timeout=240) for j in (killed, whole)
        }
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        outs = [p.communicate(timeout=60)[0] for p in procs]
        print(*outs, sep="\n")
        raters.send_signal(signal.SIGINT)
        rated, _ = raters.communicate(timeout=60)
    logs = "\n".join([*outs, _log(runs, killed), rated])
    assert all(d["status"] == "done" for d in done.values()), (done, logs)
    # resumed by w (once its own job was done) or b, whichever claimed it first
    assert done[killed["id"]]["attempt"] == 2 and done[killed["id"]]["worker"] in "wb", done
    assert f"job {killed['id']} (fapl, attempt 2): resuming from its checkpoint" in logs, logs

    ckpt = {j["id"]: load_checkpoint(runs / f"job-{j['id']}") for j in (killed, whole)}
    a, b = ckpt[killed["id"]], ckpt[whole["id"]]
    ra, rb = a.state["reward"], b.state["reward"]
    assert ra["rounds"] == rb["rounds"] == 2 and ra["labels_used"] == 8 and not ra["pending"]

    # every judgement the resumed run used is the service's, once, in id order, none
    # skipped up to its cursor (every round closed complete: that is all of them)
    stored = run_judgements(c, killed["id"])
    ids = [j["id"] for j in ra["judgements"]]
    assert ids == sorted(set(ids)) and len(ids) == 16
    cursor = ra["source"]["cursor"]
    assert set(ids) == {j["id"] for j in stored if j["id"] <= cursor} == {j["id"] for j in stored}
    for job in (killed, whole):  # nothing registered twice, nothing left open
        st = c.get(f"{V}/runs/{job['id']}/status").json()
        queries = {k: n for k, n in st["queries"].items() if n}
        assert queries == {"closed": 8} and st["judgements"] == 16, st
    assert st["segments"] == c.get(f"{V}/runs/{killed['id']}/status").json()["segments"]

    # the same run bit for bit: buffers, labels, reward model, agent
    assert a.counters == b.counters
    _same(a.buffers, b.buffers, "buffers")
    assert ra["prefs"] == rb["prefs"] and ra["pairs"] == rb["pairs"]
    np.testing.assert_array_equal(ra["lab_feats"], rb["lab_feats"])
    _same(ra["learner"]["model"], rb["learner"]["model"], "reward model")
    _same(a.agent["actor"], b.agent["actor"], "actor")
    _same(a.agent["critic"], b.agent["critic"], "critic")


class _Killed(BaseException):
    """The training process dies here (nothing in the loop catches it)."""


@pytest.mark.parametrize("db_url", ["sqlite"], indirect=True)  # not a database matter
def test_a_round_published_after_the_last_checkpoint_is_asked_again_as_it_was(
    service, tmp_path, monkeypatch
):
    """The training process dies after publishing round 2 and registering its pairs, before
    any checkpoint says so: the resumed run comes to the same round from the checkpoint
    before it and publishes it again -- its segments are registered where they are, its
    pairs under the same keys -- and ends as the uninterrupted run. In both runs the
    service's answer to round 1's registration is lost once (registered, but the trainer
    cannot know): the round is asked again with the same pairs, not new ones under the
    same keys (a 409 the job would never get past)."""
    from server.client import ApiUnreachable
    from trainer.config import TrainConfig
    from trainer.preference.service import ServiceSource
    from trainer.train import train

    s, c, token_file = service
    monkeypatch.setenv("FAPL_TOKEN", s.admin_token)
    real = ServiceSource.request
    lost, killed, crash = set(), [], []  # crash: the run that dies

    def request(self, pairs, priorities=None):
        real(self, pairs, priorities)
        if pairs[0].key == "q1" and self.run_id not in lost:
            lost.add(self.run_id)
            raise ApiUnreachable("the answer was lost")
        if pairs[0].key == "q5" and self.run_id in crash and not killed:
            killed.append(self.run_id)
            raise _Killed

    monkeypatch.setattr(ServiceSource, "request", request)

    def config(name):
        run = c.post(f"{V}/jobs", json={"kind": "fapl", "config": CONFIG}).json()["id"]
        return TrainConfig.from_dict(
            {**CONFIG, "algo": "fapl", "out": str(tmp_path / name), "progress": False,
             "service_url": s.base_url, "service_run": run,
             "service_store": str(tmp_path / "store")}
        )  # fmt: skip

    raters = subprocess.Popen(
        [sys.executable, "-m", "fapl", "rate", "--url", s.base_url, "--token-file",
         str(token_file), "--synthetic", "2", "--poll", "0.1"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO,
        preexec_fn=default_sigint,
    )  # fmt: skip
    threads = torch.get_num_threads()
    try:
        whole = config("whole")
        train(whole)
        split = config("split")
        crash.append(split.service_run)
        with pytest.raises(_Killed):
            train(split)
        before = load_checkpoint(split.out).state["reward"]
        assert before["rounds"] == 1 and not before["pending"]  # round 2 not in it
        train(split, resume=True)
    finally:
        torch.set_num_threads(threads)
        raters.send_signal(signal.SIGINT)
        raters.communicate(timeout=60)
    assert killed == crash and lost == {whole.service_run, *crash}
    for cfg in (whole, split):  # each pair registered once, all judged and used
        st = c.get(f"{V}/runs/{cfg.service_run}/status").json()
        assert {k: n for k, n in st["queries"].items() if n} == {"closed": 8}, st
        used = load_checkpoint(cfg.out).state["reward"]["judgements"]
        assert len(used) == st["judgements"] == 16
    a, b = load_checkpoint(whole.out), load_checkpoint(split.out)
    _same(a.buffers, b.buffers, "buffers")
    ra, rb = a.state["reward"], b.state["reward"]
    assert ra["prefs"] == rb["prefs"] and ra["pairs"] == rb["pairs"]
    _same(ra["learner"]["model"], rb["learner"]["model"], "reward model")
    _same(a.agent["actor"], b.agent["actor"], "actor")
