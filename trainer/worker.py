"""``fapl worker``: run the training jobs operators queue, through the service's HTTP API.

A worker is a client of the service like the UI (an operator token; it never opens the
database). Its loop::

    claim a job (a lease of --lease seconds)  ──none──▶ wait --poll seconds, again
        │
        ▼
    train it in a child process, in RUNS_DIR/job-<id>  (resuming there if a checkpoint
        │                                              exists: a job taken over from a
        │                                              worker that died)
        ├── every --heartbeat s: renew the lease, report progress and the child's last line
        │       ├── stop (an operator cancelled): SIGTERM the child, which checkpoints
        │       └── 409 (the lease was lost): SIGTERM the child, write nothing more
        ▼
    report done (with the final evaluation) or failed (with the child's last lines)

The child is ``python -m trainer.worker --child CONFIG.json``: :func:`trainer.train.train`
on the job's config, so a SIGTERM reaches the training loop's own checkpoint-and-exit. Its
output goes to ``job-<id>/train.log`` (appended across attempts), which the worker tails
into its own log and reads its progress from. The child sends itself one SIGTERM when its
parent is gone, so a worker killed with ``kill -9`` leaves no orphan training, and the
checkpoint the child writes then is where the next worker resumes once the lease has run
out. A child trains only while it holds the lock of its job directory (``train.lock``):
the next attempt's child waits until the previous one has stopped, so one job never has
two training processes at once, even when a lease runs out before the old child is done.

Job kinds: ``sac``, ``fapl`` and ``apl`` (the job's ``config`` is
:class:`trainer.config.TrainConfig` fields; ``out`` is set by the worker, ``algo`` is the
kind: a config naming another algo fails the job). FAPL / APL jobs label with the
in-process synthetic rater (``rater`` "synthetic", the default) or with the service's
raters (``rater`` "service": people in the browser, or ``fapl rate``): the worker then
sets the run's ``service_url`` (its own ``--url``), ``service_run`` (the job's id) and
``service_store`` (its ``--store``, the segment store the service replays from) and hands
the child its token in FAPL_TOKEN; the child publishes the pairs to the store, registers
them as the job's queries and polls the judgements back.

Kind ``experiment-run``: one run of ``fapl experiment paper --url``
(:mod:`trainer.experiment.jobs`). Its directory is the experiment's own
``DIR/runs/<method>-<humans>`` (not ``RUNS_DIR``), which this worker must reach at the path
the job names (a shared filesystem): it refuses the job, saying so, when it cannot; the
child runs :func:`trainer.experiment.paper.run_single` there, with the same lock, log,
heartbeats, cancel and takeover as a training job.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from server.settings import store_location

__all__ = [
    "KINDS",
    "TRAINING_KINDS",
    "EXPERIMENT_RUN",
    "WORKER_FIELDS",
    "register",
    "run_job",
    "training_config",
    "work",
]

#: Training job kinds (TrainConfig's algos; the operators' launch form offers these).
TRAINING_KINDS = ("sac", "fapl", "apl")
#: One run of ``fapl experiment paper --url`` (:mod:`trainer.experiment.jobs`).
EXPERIMENT_RUN = "experiment-run"
#: Job kinds a worker can run.
KINDS = (*TRAINING_KINDS, EXPERIMENT_RUN)
#: Seconds between attempts while the service cannot answer.
_RETRY_S = 2.0
_PROGRESS = re.compile(r"episodes?\s+(\d+)\s*/\s*(\d+)")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "worker",
        help="run queued training jobs (claims them through the service's API)",
        description="Claim queued training jobs through the service's API and run them, "
        "renewing each job's lease with heartbeats; a job whose worker died is taken over "
        "and resumed from its checkpoint.",
    )
    add_service_options(p)
    p.add_argument(
        "--runs-dir",
        type=Path,
        default=Path("runs/jobs"),
        help="where each job's run directory job-<id> goes (runs/jobs); workers "
        "that take over each other's jobs must share it",
    )
    p.add_argument(
        "--store",
        type=store_location,
        default=store_location(os.environ["FAPL_STORE_DIR"])
        if os.environ.get("FAPL_STORE_DIR")
        else None,
        help="the service's segment store, a directory or an fsspec URL such as "
        "s3://BUCKET/PREFIX (env FAPL_STORE_DIR; docs/deploy.md): FAPL / APL jobs "
        "labelled by the service's raters publish their pairs there",
    )
    p.add_argument("--kind", choices=KINDS, default=None, help="claim only jobs of this kind")
    p.add_argument("--name", default=None, help="worker name (default host:pid)")
    p.add_argument(
        "--lease",
        type=float,
        default=60.0,
        help="seconds a job stays leased without a heartbeat (60)",
    )
    p.add_argument(
        "--heartbeat",
        type=float,
        default=None,
        help="seconds between heartbeats (default: a third of --lease)",
    )
    p.add_argument("--poll", type=float, default=5.0, help="seconds between claims when idle (5)")
    p.add_argument(
        "--once", action="store_true", help="exit after one job, or at once when none is waiting"
    )
    p.add_argument("--child", type=Path, default=None, help=argparse.SUPPRESS)
    # fapl run's local worker: stop (with the job's checkpoint) when fapl run is gone
    p.add_argument("--exit-with-parent", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(handler=_handle)


def add_service_options(p: argparse.ArgumentParser) -> None:
    """``--url`` and ``--token-file`` of a command that is an operator's client of the
    service (``fapl worker``, ``fapl jobs``); :func:`read_token` reads the token."""
    p.add_argument(
        "--url",
        default=os.environ.get("FAPL_URL", "http://127.0.0.1:8000"),
        help="the service's base URL (env FAPL_URL; default http://127.0.0.1:8000)",
    )
    p.add_argument(
        "--token-file",
        type=Path,
        default=None,
        metavar="FILE",
        help="file holding an operator or admin token (else env FAPL_TOKEN)",
    )


def read_token(token_file: Path | None, prog: str) -> str | None:
    """The operator token of a service client command (``fapl worker``, ``fapl experiment
    paper --url``): ``--token-file``'s content, else env FAPL_TOKEN; an unreadable file
    stops ``prog`` with the reason."""
    if token_file is not None:
        try:
            return token_file.read_text().strip()
        except OSError as exc:
            raise SystemExit(f"{prog}: cannot read --token-file: {exc}") from None
    return os.environ.get("FAPL_TOKEN")


def _handle(args: argparse.Namespace) -> int:
    if args.child is not None:
        return _child(args.child)
    from server.client import ApiClient

    token = read_token(args.token_file, "fapl worker")
    if not token:
        print("fapl worker: no token: give --token-file or set FAPL_TOKEN", file=sys.stderr)
        return 2
    from server.leases import LEASE_RANGE_S

    low, high = LEASE_RANGE_S
    if not low <= args.lease <= high or args.poll <= 0:
        print(f"fapl worker: --lease must be {low:g}..{high:g} s and --poll > 0", file=sys.stderr)
        return 2
    beat = args.heartbeat if args.heartbeat is not None else args.lease / 3
    if not 0 < beat < args.lease:
        print("fapl worker: --heartbeat must be > 0 and below --lease", file=sys.stderr)
        return 2
    name = args.name or f"{socket.gethostname()}:{os.getpid()}"
    if args.exit_with_parent:
        from fapl.process import exit_with_parent

        exit_with_parent()
    with ApiClient(args.url, token) as api:
        return work(
            api,
            name,
            args.runs_dir,
            store=args.store,
            kind=args.kind,
            lease_s=args.lease,
            heartbeat_s=beat,
            poll_s=args.poll,
            once=args.once,
        )


def _say(message: str) -> None:
    print(f"fapl worker: {message}", flush=True)


def work(
    api: Any,
    name: str,
    runs_dir: Path,
    *,
    store: Path | str | None = None,
    kind: str | None = None,
    lease_s: float = 60.0,
    heartbeat_s: float = 20.0,
    poll_s: float = 5.0,
    once: bool = False,
) -> int:
    """Claim and run jobs until interrupted (or, with ``once``, one job / none waiting)."""
    from server.client import TRANSIENT

    stopping = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stopping.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    # What a job needs (TrainConfig imports torch: seconds on a busy machine) is loaded
    # before the first claim: a lease must not run out while the worker imports, or another
    # worker takes the job over from one that is only starting it.
    import trainer.config  # noqa: F401
    import trainer.experiment.jobs  # noqa: F401

    try:
        _say(f"{name} polling {api.base_url} for jobs every {poll_s:g} s")
        unreachable = False
        while not stopping.is_set():
            try:
                job = api.claim_job(name, kind=kind, lease_s=lease_s)
            except TRANSIENT as exc:  # not up yet, or it or its database is down: wait, again
                if not unreachable:
                    _say(f"the service cannot answer ({exc}); retrying every {poll_s:g} s")
                unreachable = True
                stopping.wait(poll_s)
                continue
            if unreachable:
                _say("the service answers again")
                unreachable = False
            if job is None:
                if once:
                    _say("no job waiting")
                    return 0
                stopping.wait(poll_s)
                continue
            run_job(
                api,
                job,
                runs_dir,
                store=store,
                lease_s=lease_s,
                heartbeat_s=heartbeat_s,
                stop=stopping,
            )
            if once:
                return 0
        return 0
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


#: metrics.csv keys the worker reports to the service as the run's learning curves
#: (``POST /runs/{id}/metrics``, the operators' plots) -> the curve's name there.
CURVES = {
    "charts/eval_success_rate": "success_rate",
    "charts/eval_discomfort_frequency": "discomfort_frequency",
    "charts/eval_collision_rate": "collision_rate",
    "charts/pref_labels": "labels_used",
    "charts/pref_val_accuracy": "reward_model_accuracy",
}


class _CurveTail:
    """New rows of a run's metrics.csv whose key is one of :data:`CURVES`, each reported
    once: after a takeover, points the service already holds (by step) are not sent again."""

    def __init__(self, api: Any, run_id: int, path: Path) -> None:
        self.api, self.run_id, self.path, self.offset = api, run_id, path, 0
        self.last: dict[str, int] = {}
        cursor = 0
        while True:
            points, next_cursor = api.metrics(run_id, after=cursor)
            for p in points:
                self.last[p.name] = max(self.last.get(p.name, -1), p.step)
            if not points or next_cursor == cursor:
                break
            cursor = next_cursor

    def report(self) -> int:
        if not self.path.exists():
            return 0
        with open(self.path) as f:
            f.seek(self.offset)
            text = f.read()
        if not text.endswith("\n"):
            text = text[: text.rfind("\n") + 1]  # a row still being written waits
        self.offset += len(text.encode())
        points = []
        for row in text.splitlines():
            step, key, value = row.split(",", 2)
            name = CURVES.get(key)
            if name is None or not step.isdigit() or int(step) <= self.last.get(name, -1):
                continue
            number = float(value)
            if number == number and abs(number) != float("inf"):  # finite only
                points.append((int(step), name, number))
                self.last[name] = int(step)
        if points:
            self.api.report_metrics(self.run_id, points)
        return len(points)


def run_job(
    api: Any,
    job: Any,
    runs_dir: Path,
    *,
    lease_s: float,
    heartbeat_s: float,
    store: Path | str | None = None,
    stop: threading.Event | None = None,
    on_line: Callable[[str], None] | None = None,
) -> str:
    """Train ``job`` in a child process under its lease; returns how it ended: "done",
    "failed", "cancelled", "lost" (another attempt holds it) or "stopped" (this worker was
    asked to stop: the child checkpointed, the lease runs out and another worker resumes)."""
    from server.client import TRANSIENT, Conflict
    from trainer.checkpoint import has_checkpoint

    def patiently(call: Callable[..., Any], *args: Any, **kw: Any) -> Any:
        """``call`` sent again every few seconds while the service cannot answer (down,
        or its database is: 503); None if this worker is asked to stop meanwhile."""
        warned = False
        while True:
            try:
                return call(*args, **kw)
            except TRANSIENT as exc:
                if not warned:
                    _say(f"job {job.id}: the service cannot answer ({exc}); retrying")
                    warned = True
            if stop is not None and stop.wait(_RETRY_S):
                return None
            if stop is None:
                time.sleep(_RETRY_S)

    if job.kind not in KINDS:
        patiently(
            api.report_status, job, "failed", f"this worker cannot run jobs of kind {job.kind!r}"
        )
        return "failed"
    prepare = _prepare_experiment_run if job.kind == EXPERIMENT_RUN else _prepare_training
    try:  # a bad config fails the job with the field's name, before any child starts
        out, config, env = prepare(api, job, runs_dir, store)
    except _Refused as exc:
        patiently(api.report_status, job, "failed", str(exc))
        _say(f"job {job.id}: failed, {exc}")
        return "failed"
    spec = out / "job.json"
    resume = has_checkpoint(out)
    # the child decides on resuming
    spec.write_text(json.dumps({"kind": job.kind, "out": str(out), "config": config}))
    how = "resuming from its checkpoint" if resume else "starting"
    _say(f"job {job.id} ({job.kind}, attempt {job.attempt}): {how} in {out}")
    # The child writes to a log file in its run directory, not to a pipe: a pipe whose
    # reader died (a worker killed with -9) would break the child's next progress line
    # before it could write its checkpoint. The worker tails the file.
    log_path = out / "train.log"
    with open(log_path, "a") as log:
        start = log.tell()
        child = subprocess.Popen(
            [sys.executable, "-m", "trainer.worker", "--child", str(spec)],
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            # Its own session: only this worker signals it, exactly once (a Ctrl-C meant for
            # the worker must not reach the child too: a second signal skips the checkpoint).
            start_new_session=True,
        )
    tail: deque[str] = deque(maxlen=20)

    def pump() -> None:
        with open(log_path) as f:
            f.seek(start)
            while True:
                line = f.readline()
                if not line:
                    if child.poll() is not None:
                        line = f.readline()
                        if not line:
                            return
                    else:
                        time.sleep(0.1)
                        continue
                line = line.rstrip("\n")
                tail.append(line)
                print(f"[job {job.id}] {line}", flush=True)  # the worker's log shows the run's
                if on_line is not None:
                    on_line(line)

    curves = patiently(_CurveTail, api, job.id, out / "metrics.csv")
    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    ended = None
    next_beat = time.monotonic()  # the first beat at once: the lease runs from the claim
    while child.poll() is None:
        if stop is not None and stop.is_set() and ended is None:
            ended = "stopped"
            child.send_signal(signal.SIGTERM)
        if time.monotonic() >= next_beat and ended is None:
            next_beat = time.monotonic()  # the first beat at once: the lease runs from the claim
            progress = message = None
            for line in reversed(tail):
                m = _PROGRESS.search(line)
                if m and int(m.group(2)) > 0:
                    progress = min(1.0, int(m.group(1)) / int(m.group(2)))
                    message = line[-500:]
                    break
            try:
                answer = api.heartbeat(job, progress=progress, message=message, lease_s=lease_s)
                if curves is not None:
                    curves.report()
            except TRANSIENT as exc:  # the service or its database is down: train on, beat later
                _say(f"job {job.id}: heartbeat failed ({exc}); retrying")
            except Conflict as exc:
                ended = "lost"
                _say(f"job {job.id}: lease lost ({exc.detail}); stopping the child")
                child.send_signal(signal.SIGTERM)
            else:
                if answer.stop:
                    ended = "cancelled"
                    _say(f"job {job.id} was cancelled; the child checkpoints and stops")
                    child.send_signal(signal.SIGTERM)
        time.sleep(0.2)
    reader.join(timeout=5)
    code = child.returncode
    if ended is not None:
        _say(f"job {job.id}: {ended} (child exit {code})")
        return ended
    if code == 0 and curves is not None:
        patiently(curves.report)  # the final evaluation's points
    last = "\n".join(tail)[-2000:]
    status = "done" if code == 0 else "failed"
    message = (tail[-1] if tail else "") if code == 0 else f"exit {code}: {last}"
    try:
        # Held until the service takes it: a job that trained to the end is reported done
        # however long the database was away (if another worker took the job over
        # meanwhile, this attempt is stale: 409).
        answered = patiently(api.report_status, job, status, message[-10_000:])
    except Conflict as exc:
        _say(f"job {job.id}: finished but the lease was lost ({exc.detail})")
        return "lost"
    if answered is None:
        _say(f"job {job.id}: {status} but not reported (stopping); another worker resumes it")
        return "stopped"
    _say(f"job {job.id}: {status}")
    return status


class _Refused(Exception):
    """This worker does not start the job (a bad config, a directory it cannot reach): the
    job fails with this message."""


def _prepare_training(
    api: Any, job: Any, runs_dir: Path, store: Path | str | None
) -> tuple[Path, dict[str, Any], dict[str, str] | None]:
    """A ``sac`` / ``fapl`` / ``apl`` job's run directory, child config (TrainConfig
    fields) and child environment (None: the worker's)."""
    out = (runs_dir / f"job-{job.id}").resolve()
    service = None
    if store is not None:
        where = store if isinstance(store, str) else str(store.resolve())
        service = (api.base_url, job.id, where)
    try:
        config = training_config(job.kind, job.config, out=str(out), service=service)
    except ValueError as exc:
        raise _Refused(f"bad config: {exc}") from None
    env = None
    if job.kind != "sac" and config.get("rater") == "service":  # the service's raters label
        env = {**os.environ, "FAPL_TOKEN": api.token or ""}
    out.mkdir(parents=True, exist_ok=True)
    return out, config, env


#: The config fields a worker sets for a training job (``fapl jobs submit`` refuses a config
#: giving them; ``algo`` is the job's kind).
WORKER_FIELDS = ("out", "service_url", "service_run", "service_store")


def training_config(
    kind: str,
    config: dict[str, Any],
    *,
    out: str,
    service: tuple[str, int, str] | None,
) -> dict[str, Any]:
    """The :class:`trainer.config.TrainConfig` fields a ``sac`` / ``fapl`` / ``apl`` job
    trains with: its ``config``, ``algo`` its kind, ``out`` its run directory and, when
    its service's raters label it (rater "service"), where the service is: ``service``
    (base URL, the job's id, the segment store; None: this worker has no store). Raises
    ValueError naming the field when that is no valid TrainConfig, or the config names
    another algo than the kind."""
    from trainer.config import TrainConfig

    if config.get("algo", kind) != kind:
        raise ValueError(f"algo {config['algo']!r} in a job of kind {kind!r}")
    filled = {**config, "algo": kind, "out": out}
    if kind != "sac" and filled.get("rater") == "service":
        if service is None:
            raise ValueError("rater 'service' needs a worker started with --store")
        filled.update(zip(("service_url", "service_run", "service_store"), service, strict=True))
    try:
        TrainConfig.from_dict(filled)
    except TypeError as exc:  # a field of the wrong type the dataclass itself refused
        raise ValueError(str(exc)) from None
    return filled


def _prepare_experiment_run(
    api: Any, job: Any, runs_dir: Path, store: Path | str | None
) -> tuple[Path, dict[str, Any], None]:
    """An ``experiment-run`` job's run directory (the experiment's own
    ``DIR/runs/<method>-<humans>``, which this worker must reach) and config."""
    from trainer.experiment.jobs import parse, unreachable

    try:
        exp, run, experiment_id = parse(job.config)
    except ValueError as exc:
        raise _Refused(f"bad config: {exc}") from None
    why = unreachable(exp, experiment_id)
    if why is not None:
        raise _Refused(why)
    return exp.run_dir(run), dict(job.config), None


class _Stopped(Exception):
    """A SIGTERM before training started: nothing to checkpoint, stop now."""


def _stop_early(signum: int, frame: object) -> None:
    raise _Stopped(signal.Signals(signum).name)


def _child(spec_path: Path) -> int:
    """The training process of one job (see the module docstring).

    One training process at a time per job directory: it trains only while it holds an
    exclusive lock on ``train.lock`` there. A job taken over from a worker that died (or
    lost its lease) may still have that worker's child writing its checkpoint; the new one
    waits for it to stop, and only then decides whether to resume (the checkpoint it finds
    then). The kernel releases the lock when a holder exits, however it exits; on a shared
    filesystem the lock must be one every machine sees (NFSv4 locks, docs/deploy.md).
    """
    import fcntl

    from fapl.process import exit_with_parent

    # Until train() installs its own handlers (a checkpoint at the end of the step), a
    # SIGTERM (a cancel, or a dead worker) stops this process cleanly, releasing the lock.
    signal.signal(signal.SIGTERM, _stop_early)
    exit_with_parent()  # a worker killed with -9: this child checkpoints and stops
    spec = json.loads(spec_path.read_text())
    out = Path(spec.get("out") or spec["config"]["out"])
    experiment = spec.get("kind") == EXPERIMENT_RUN
    pid = os.getpid()
    try:
        with open(out / "train.lock", "a") as lock:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                print(f"training process {pid} waits for the previous one to stop", flush=True)
                fcntl.flock(lock, fcntl.LOCK_EX)
            print(f"training process {pid} holds {out}", flush=True)
            try:
                if experiment:
                    from trainer.experiment.jobs import run_child

                    summary = run_child(spec["config"])
                else:
                    summary = _train_job(spec, out)
            finally:
                print(f"training process {pid} releases {out}", flush=True)
    except _Stopped as exc:
        if experiment:  # a baseline's training or an evaluation: the next attempt redoes it
            print(f"run process {pid}: {exc}; stopped (the next attempt continues)", flush=True)
        else:
            print(f"training process {pid}: {exc} before training started; stopped", flush=True)
        return 143
    except KeyboardInterrupt as exc:  # TrainingInterrupted: it wrote its checkpoint first
        if experiment:  # APL / FAPL checkpointed
            print(f"run process {pid}: {exc}; stopped (the next attempt resumes)", flush=True)
        else:  # a cancel, a worker stopping or dead: where a takeover resumes
            print(f"training process {pid}: {exc}", flush=True)
        return 143
    print(summary, flush=True)  # the last line: the job's message once it is done
    return 0


def _train_job(spec: dict[str, Any], out: Path) -> str:
    """Train (or resume) the job; returns its one-line summary."""
    from trainer.checkpoint import has_checkpoint
    from trainer.config import TrainConfig
    from trainer.train import train

    cfg = TrainConfig.from_dict(spec["config"])
    # Decided under the lock: the checkpoint the previous attempt left when it stopped (or
    # the previous one, checkpoint.old, when it was killed while replacing it).
    result = train(cfg, resume=has_checkpoint(out))
    ev = result.final_eval or {}
    summary = ", ".join(f"{k} {ev[k]:.3f}" for k in ("success_rate", "collision_rate") if k in ev)
    return f"trained {result.episodes} episodes -> {result.out}; eval {summary or 'none'}"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m trainer.worker")
    sub = parser.add_subparsers()
    register(sub)
    sys.exit(_handle(parser.parse_args(["worker", *sys.argv[1:]])))
