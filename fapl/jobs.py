"""``fapl jobs``: operators submit, list, inspect and cancel training jobs from a shell.

Like the web UI's Runs tab, a client of the service's HTTP API (:class:`server.client.ApiClient`)
with an operator or admin token (``--token-file``, else env FAPL_TOKEN); it never opens the
database. ``fapl worker`` runs the jobs (docs/jobs.md)::

    fapl jobs submit fapl --config job.toml --humans 10 --labels 300 --rater service
    fapl jobs list
    fapl jobs show 3
    fapl jobs cancel 3

``submit`` takes the job's kind (``sac``, ``fapl``, ``apl``) and its config:
:class:`trainer.config.TrainConfig` fields from a JSON object or TOML table (``--config``),
with ``fapl train``'s options on top (the same names and defaults; an option not given
leaves the field to the file, else to TrainConfig's default). The config is checked as the
worker will build it before anything is sent (``algo`` is the kind; ``out`` and, for
``rater`` "service", where the service is are the worker's to set): a bad one is refused
with the field's name and exit code 2, and nothing is written. Exit code 1: the service
could not be reached or refused the request (the reason is printed).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from trainer.cli import add_config_options, given_options
from trainer.flags import PREFERENCE
from trainer.worker import TRAINING_KINDS, WORKER_FIELDS, add_service_options

__all__ = ["register"]

_PROG = "fapl jobs"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "jobs",
        help="submit, list, inspect and cancel training jobs (through the service's API)",
        description="Operators' training jobs through the labelling service's HTTP API, "
        "with an operator or admin token; fapl worker runs them (docs/jobs.md).",
    )
    sub = p.add_subparsers(dest="jobs_command", metavar="ACTION", required=True)
    service = argparse.ArgumentParser(add_help=False)
    add_service_options(service)
    as_json = argparse.ArgumentParser(add_help=False)
    as_json.add_argument("--json", action="store_true", help="print JSON instead of text")

    submit = sub.add_parser(
        "submit",
        parents=[service, as_json],
        help="queue a training job; prints its id",
        description="Queue a training job of KIND for fapl worker and print its id. Its "
        "config: TrainConfig fields from --config, with the options below on top (unset "
        "ones keep the file's value, else TrainConfig's default, in parentheses). The "
        "worker sets the run directory (out) and, for --rater service, where the service "
        "is. A config the worker would refuse is refused here, naming the field, and "
        "nothing is queued.",
    )
    submit.add_argument("kind", choices=TRAINING_KINDS, help="the training algorithm")
    submit.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="TrainConfig fields: a JSON object (.json) or a TOML table (.toml), SAC's in "
        "a 'sac' object / [sac] table",
    )
    groups = add_config_options(submit, skip=frozenset({"algo", *WORKER_FIELDS}))
    groups[PREFERENCE].title = "preference learning (KIND fapl | apl; Algorithms 2-3)"
    submit.set_defaults(handler=_submit)

    ls = sub.add_parser(
        "list",
        parents=[service, as_json],
        help="the jobs, newest first: status, progress, heartbeat age, worker",
        description="The jobs, newest first: id, kind, status, progress (the fraction of "
        "episodes done), the age of the last heartbeat of its worker, and the worker.",
    )
    ls.add_argument(
        "--status", default=None, help="only jobs of this status: queued, running, done, "
        "failed or cancelled",
    )  # fmt: skip
    ls.add_argument("--limit", type=int, default=50, help="at most this many jobs (50)")
    ls.set_defaults(handler=_list)

    show = sub.add_parser(
        "show",
        parents=[service, as_json],
        help="one job: status, lease, times, message and config",
        description="One job in full: status, attempt, progress, worker and heartbeat, "
        "lease, times, its last message and its config.",
    )
    show.add_argument("job", type=int, help="the job's id")
    show.set_defaults(handler=_show)

    cancel = sub.add_parser(
        "cancel",
        parents=[service, as_json],
        help="cancel a queued or running job",
        description="Cancel a queued or running job: its open queries are withdrawn, and "
        "a worker running it stops it at its next heartbeat, with a checkpoint.",
    )
    cancel.add_argument("job", type=int, help="the job's id")
    cancel.set_defaults(handler=_cancel)


class _Refused(Exception):
    """Bad input: said on stderr with exit code 2, nothing sent."""


def read_config(path: Path) -> dict[str, Any]:
    """A job config file: a JSON object, or a TOML table when it ends in ``.toml``."""
    try:
        text = path.read_text()
    except OSError as exc:
        raise _Refused(f"--config: cannot read {str(path)!r}: {exc.strerror}") from None
    try:
        if path.suffix.lower() == ".toml":
            import tomllib

            config = tomllib.loads(text)
        else:
            config = json.loads(text)
    except ValueError as exc:  # json.JSONDecodeError, tomllib.TOMLDecodeError
        kind = "TOML" if path.suffix.lower() == ".toml" else "JSON"
        raise _Refused(f"--config: {str(path)!r} is no valid {kind}: {exc}") from None
    if not isinstance(config, dict):
        raise _Refused(f"--config: {str(path)!r} holds no JSON object of TrainConfig fields")
    return config


def job_config(kind: str, file_config: dict[str, Any], args: argparse.Namespace) -> dict:
    """The config of a job of ``kind``: ``file_config`` with the options given on top,
    checked as the worker will build it (:func:`trainer.worker.training_config`)."""
    from trainer.worker import training_config

    config = dict(file_config)
    top, sac = given_options(args)
    config.update(top)
    if sac:  # over the file's SAC fields (TrainConfig.from_dict fills in the rest)
        base = config.get("sac", {})
        if isinstance(base, dict):  # else the check below refuses the file's value
            config["sac"] = {**base, **sac}
    if isinstance(config.get("sac"), dict) and "hidden_sizes" in config["sac"]:
        config["sac"]["hidden_sizes"] = list(config["sac"]["hidden_sizes"])  # JSON
    given = [name for name in WORKER_FIELDS if name in config]
    if given:
        raise _Refused(
            f"config: {', '.join(given)} {'is' if len(given) == 1 else 'are'} set by the worker "
            f"(its --runs-dir, and for rater 'service' its --url and --store): leave "
            f"{'it' if len(given) == 1 else 'them'} out"
        )
    try:  # where the service is stands in for the worker's values
        training_config(kind, config, out="job", service=("http://service", 1, "store"))
    except ValueError as exc:
        raise _Refused(f"bad config: {exc}") from None
    return config


def _error(message: str, code: int) -> int:
    print(f"{_PROG}: error: {message}", file=sys.stderr)
    return code


def _call(args: argparse.Namespace, what: Any) -> int:
    """``what(api)`` with a client of ``--url`` and the token; the service's failures said
    plainly (exit code 1)."""
    from server.client import (
        ApiClient,
        ApiError,
        ApiUnreachable,
        Forbidden,
        ServiceUnavailable,
        Unauthorized,
    )
    from trainer.worker import read_token

    token = read_token(args.token_file, _PROG)
    if not token:
        return _error("no token: give --token-file or set FAPL_TOKEN (an operator's)", 2)
    url = args.url
    try:
        with ApiClient(url, token) as api:
            return int(what(api) or 0)
    except ApiUnreachable as exc:
        return _error(f"cannot reach the service at {url} (is fapl serve running?): {exc}", 1)
    except Unauthorized as exc:
        return _error(
            f"the service at {url} does not accept this token ({exc.detail}): give an "
            "operator's or admin's token with --token-file or FAPL_TOKEN",
            1,
        )
    except Forbidden as exc:
        return _error(f"{exc.detail}: jobs take an operator's or admin's token", 1)
    except ServiceUnavailable as exc:
        return _error(f"the service at {url} cannot answer now ({exc.detail}); try again", 1)
    except ApiError as exc:  # 404 no such job, 409 not cancellable, 422 ...
        return _error(str(exc.detail), 1)


def _job_json(job: Any) -> dict[str, Any]:
    return {k: v.isoformat() if isinstance(v, datetime) else v for k, v in asdict(job).items()}


def _progress(job: Any) -> str:
    return "—" if job.progress is None else f"{100 * job.progress:.0f}%"


def _submit(args: argparse.Namespace) -> int:
    try:
        config = job_config(args.kind, read_config(args.config) if args.config else {}, args)
    except _Refused as exc:
        return _error(str(exc), 2)

    def submit(api: Any) -> None:
        job = api.create_job(args.kind, config)
        if args.json:
            print(json.dumps(_job_json(job)))
            return
        print(job.id)
        print(
            f"{_PROG}: queued {job.kind} job {job.id}; a worker claims it (fapl jobs show "
            f"{job.id})",
            file=sys.stderr,
        )

    return _call(args, submit)


def _list(args: argparse.Namespace) -> int:
    from server.client import ago

    def show(api: Any) -> None:
        jobs = api.list_jobs(status=args.status, limit=args.limit)
        if args.json:
            print(json.dumps([_job_json(j) for j in jobs]))
            return
        if not jobs:
            print("no jobs" + (f" {args.status}" if args.status else ""))
            return
        now = datetime.now(UTC)
        print(f"{'id':>5}  {'kind':<14} {'status':<9} {'progress':>8}  {'heartbeat':<11} worker")
        for j in jobs:
            print(
                f"{j.id:>5}  {j.kind:<14} {j.status:<9} {_progress(j):>8}  "
                f"{ago(j.heartbeat_at, now):<11} {j.worker or '—'}"
            )

    return _call(args, show)


def _show(args: argparse.Namespace) -> int:
    from server.client import ago

    def show(api: Any) -> None:
        j = api.get_job(args.job)
        if args.json:
            print(json.dumps(_job_json(j)))
            return
        now = datetime.now(UTC)

        def when(t: datetime | None) -> str:
            return "—" if t is None else f"{t.isoformat(timespec='seconds')} ({ago(t, now)})"

        print(f"job {j.id} ({j.kind}): {j.status}, attempt {j.attempt}, progress {_progress(j)}")
        print(f"  worker:    {j.worker or '—'}, heartbeat {ago(j.heartbeat_at, now)}")
        if j.lease_expires_at is not None:
            print(f"  lease:     until {j.lease_expires_at.isoformat(timespec='seconds')}")
        print(f"  created:   {when(j.created_at)}")
        print(f"  started:   {when(j.started_at)}")
        print(f"  finished:  {when(j.finished_at)}")
        print(f"  message:   {j.message or '—'}")
        print("  config:    " + json.dumps(j.config, indent=2).replace("\n", "\n  "))

    return _call(args, show)


def _cancel(args: argparse.Namespace) -> int:
    def cancel(api: Any) -> None:
        job = api.cancel_job(args.job)
        if args.json:
            print(json.dumps(_job_json(job)))
            return
        print(
            f"job {job.id} is {job.status}: its open pairs are withdrawn, and a worker running "
            "it stops it with a checkpoint at its next heartbeat"
        )

    return _call(args, cancel)
