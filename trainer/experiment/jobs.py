"""The experiment's runs as the labelling service's jobs (``fapl experiment paper --url``).

One job per run, of kind ``experiment-run`` (:data:`KIND`), config::

    {"experiment": ID, "dir": DIR, "budget": "tiny", "seed": 0, "method": "sarl", "humans": 5}

``DIR`` is the experiment directory as the submitting host sees it (absolute) and ``ID``
the id in its ``experiment.json``. A worker (``fapl worker``, :mod:`trainer.worker`) runs
the job in a child process with :func:`trainer.experiment.paper.run_single` into
``DIR/runs/<method>-<humans>/``: the very function the in-process experiment runs each run
with, so both give the same results. The worker must see ``DIR`` at the same path (one
machine, or a shared filesystem): it checks ``DIR/experiment.json`` and its ID first
(:func:`unreachable`) and fails the job saying so when it cannot.

The submitting side (:func:`run_remote`) skips the runs that have their ``run.json``,
reuses a queued or running job whose config is the run's (a second invocation never
duplicates one), submits one for every other run, then waits, printing which runs are
queued, running (on which worker) and done; a run whose job failed or was cancelled
raises :class:`RunFailed` with the job's reason (the other jobs stay queued or running:
the same command again picks them up and submits the failed run once more).
"""

from __future__ import annotations

import socket
import time
from pathlib import Path
from typing import Any

from trainer.experiment.budgets import BUDGETS
from trainer.experiment.paper import METHODS, Experiment, ExperimentMismatch, Run, _check_same

__all__ = ["KIND", "RunFailed", "job_config", "parse", "unreachable", "run_child", "run_remote"]

#: The job kind of one experiment run.
KIND = "experiment-run"
_FIELDS = ("experiment", "dir", "budget", "seed", "method", "humans")
#: Seconds a job may be done before its run.json shows up here (a shared filesystem's
#: attribute cache) before the run counts as written somewhere this host does not see.
_VISIBLE_S = 30.0
#: Seconds between the submitting side's looks at its jobs.
POLL_S = 2.0
_sleep = time.sleep  # between polls (a test's Ctrl-C comes here)


class RunFailed(RuntimeError):
    """A run's job ended failed or cancelled (the message says which, where and why)."""


def job_config(experiment_id: str, exp: Experiment, run: Run) -> dict[str, Any]:
    """The config of ``run``'s job."""
    return {
        "experiment": experiment_id,
        "dir": str(exp.out.resolve()),
        "budget": exp.budget.name,
        "seed": exp.seed,
        "method": run.method,
        "humans": run.humans,
    }


def parse(config: dict[str, Any]) -> tuple[Experiment, Run, str]:
    """A job's config as (the one-run experiment, the run, the experiment id); ValueError
    naming the field that is wrong."""
    unknown = sorted(set(config) - set(_FIELDS))
    missing = [k for k in _FIELDS if k not in config]
    if unknown or missing:
        raise ValueError(
            f"an {KIND} config has the fields {', '.join(_FIELDS)}"
            + (f"; unknown: {', '.join(unknown)}" if unknown else "")
            + (f"; missing: {', '.join(missing)}" if missing else "")
        )
    if config["budget"] not in BUDGETS:
        raise ValueError(f"budget {config['budget']!r}: expected one of {', '.join(BUDGETS)}")
    if config["method"] not in METHODS:
        raise ValueError(f"method {config['method']!r}: expected one of {', '.join(METHODS)}")
    for key, low in (("humans", 1), ("seed", 0)):
        v = config[key]
        if not isinstance(v, int) or isinstance(v, bool) or v < low:
            raise ValueError(f"{key} {v!r}: expected an integer >= {low}")
    if not isinstance(config["dir"], str) or not Path(config["dir"]).is_absolute():
        raise ValueError(f"dir {config['dir']!r}: expected an absolute path")
    if not isinstance(config["experiment"], str) or not config["experiment"]:
        raise ValueError(f"experiment {config['experiment']!r}: expected the id in experiment.json")
    run = Run(config["method"], config["humans"])
    exp = Experiment(
        Path(config["dir"]), BUDGETS[config["budget"]], (run.humans,), config["seed"], print, [run]
    )
    return exp, run, config["experiment"]


def unreachable(exp: Experiment, experiment_id: str) -> str | None:
    """Why this host cannot run the job's run (None: it can): ``DIR/experiment.json`` must
    be here, be the submitted experiment's, and the run's directory writable."""
    where = f"worker host {socket.gethostname()}"
    shared = (
        "the workers must see the experiment directory at the same path as the host that "
        "ran fapl experiment paper --url (one machine, or a shared filesystem; "
        "docs/experiment.md)"
    )
    path = exp.out / "experiment.json"
    try:
        meta = _check_same(exp.out, exp.budget, exp.seed) if path.is_file() else None
    except ExperimentMismatch as exc:
        return f"{where}: {exc}"
    except (OSError, ValueError) as exc:
        return f"{where} cannot read {path}: {exc}"
    if meta is None:
        return f"{where} cannot reach {exp.out} (no experiment.json there): {shared}"
    if meta.get("id") != experiment_id:
        return (
            f"{where}: {path} belongs to another experiment (id {meta.get('id')}, the job's "
            f"{experiment_id}): {shared}"
        )
    run_dir = exp.run_dir(exp.runs[0])
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"{where} cannot create the run directory {run_dir}: {exc}"
    return None


def run_child(config: dict[str, Any]) -> str:
    """The job's run in this (the job's child) process; returns its one-line summary."""
    from trainer.experiment.paper import run_single

    exp, run, _ = parse(config)

    def say(line: str) -> None:
        print(line, flush=True)

    result = run_single(exp.out, exp.budget, exp.seed, run, say)
    m = result["metrics"]
    return (
        f"{run.name}: success {m['success_rate']:.2f} collision {m['collision_rate']:.2f} "
        f"time-out {m['timeout_rate']:.2f} discomfort {m['discomfort_frequency']:.3f} "
        f"-> {exp.run_dir(run) / 'run.json'}"
    )


def _live_jobs(api: Any, wanted: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Queued or running jobs whose config is one of ``wanted``'s (run name -> config):
    run name -> the oldest such job."""
    found: dict[str, Any] = {}
    for status in ("running", "queued"):
        for job in api.list_jobs(status=status, limit=1000):
            if job.kind != KIND:
                continue
            for name, config in wanted.items():
                if job.config == config and (name not in found or job.id < found[name].id):
                    found[name] = job
    return found


def _state(job: Any) -> str:
    if job.status == "running":
        pct = "" if job.progress is None else f" {100 * job.progress:.0f}%"
        return f"running on {job.worker}{pct}"
    return job.status


def run_remote(
    api: Any, exp: Experiment, experiment_id: str, *, poll_s: float | None = None
) -> list[dict[str, Any]]:
    """The experiment's runs as jobs of the service ``api`` talks to (module docstring),
    looking at them every ``poll_s`` s (:data:`POLL_S`); returns every run's run.json
    content in plan order once all are done. Raises :class:`RunFailed` for a failed or
    cancelled job; KeyboardInterrupt leaves the jobs queued or running."""
    from server.client import TRANSIENT

    say, n = exp.say, len(exp.runs)
    pause = POLL_S if poll_s is None else poll_s

    def patiently(call: Any, *args: Any) -> Any:
        """``call`` again every ``pause`` s while the service cannot answer (down, or its
        database is: 503); a job whose creation was answered by no one may then be
        submitted twice: its second run finds the first one's run.json and is skipped."""
        warned = False
        while True:
            try:
                return call(*args)
            except TRANSIENT as exc:
                if not warned:
                    say(f"the service cannot answer ({exc}); retrying every {pause:g} s")
                    warned = True
            _sleep(pause)

    results: dict[str, dict[str, Any]] = {}
    todo: dict[str, tuple[int, Run]] = {}
    for i, run in enumerate(exp.runs, 1):
        done = exp.finished(run)
        if done is not None:
            exp._line(i, run, f"finished earlier, skipped ({exp.run_dir(run) / 'run.json'})")
            results[run.name] = done
        else:
            todo[run.name] = (i, run)
    wanted = {name: job_config(experiment_id, exp, run) for name, (_, run) in todo.items()}
    jobs = patiently(_live_jobs, api, wanted)
    for name, (i, run) in todo.items():
        if name in jobs:
            exp._line(i, run, f"reusing job {jobs[name].id} ({_state(jobs[name])})")
        else:
            jobs[name] = patiently(api.create_job, KIND, wanted[name])
            exp._line(i, run, f"submitted as job {jobs[name].id}")
    if todo:
        say(
            f"waiting for {len(todo)} jobs at {api.base_url} (Ctrl-C stops waiting; the jobs "
            "stay queued or running)"
        )
    seen: dict[str, tuple] = {}
    done_at: dict[str, float] = {}
    last_summary = ""
    while todo:
        for name, (i, run) in list(todo.items()):
            job = patiently(api.get_job, jobs[name].id)
            jobs[name] = job
            key = (job.status, job.worker, job.attempt)
            if key != seen.get(name) and job.status != "done":
                seen[name] = key
                again = f", attempt {job.attempt}" if job.attempt > 1 else ""
                exp._line(i, run, f"job {job.id} {_state(job)}{again}")
            if job.status in ("failed", "cancelled"):
                raise RunFailed(
                    f"run {run.name}: job {job.id} {job.status}"
                    + (f" on worker {job.worker}" if job.worker else "")
                    + f": {job.message or 'no reason given'}"
                )
            if job.status != "done":
                continue
            result = exp.finished(run)
            if result is None:
                first = done_at.setdefault(name, time.monotonic())
                if time.monotonic() - first > _VISIBLE_S:
                    raise RunFailed(
                        f"run {run.name}: job {job.id} is done on worker {job.worker}, but "
                        f"{exp.run_dir(run) / 'run.json'} is not on this host: the worker "
                        "wrote into a directory of the same name that this host does not see "
                        "(share the experiment directory with the workers: docs/experiment.md)"
                    )
                continue
            del todo[name]
            results[name] = {**result, "job": {"id": job.id, "worker": job.worker}}
            m = result["metrics"]
            exp._line(
                i,
                run,
                f"done on {job.worker} (job {job.id}): success {m['success_rate']:.2f} "
                f"collision {m['collision_rate']:.2f} time-out {m['timeout_rate']:.2f} "
                f"discomfort {m['discomfort_frequency']:.3f}",
            )
        running = [
            f"{name} {_state(jobs[name])}" for name in todo if jobs[name].status == "running"
        ]
        queued = sum(jobs[name].status == "queued" for name in todo)
        summary = (
            f"jobs: {len(results)}/{n} done, {len(running)} running"
            + (f" ({', '.join(running)})" if running else "")
            + f", {queued} queued"
        )
        if todo and summary != last_summary:
            say(summary)
            last_summary = summary
        if todo:
            _sleep(pause)
    return [results[run.name] for run in exp.runs]
