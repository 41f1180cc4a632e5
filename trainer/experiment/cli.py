"""``fapl experiment paper``: the paper's experiment as one command (docs/experiment.md).

Heavy imports happen in the handler, so ``fapl --help`` stays fast.
"""

from __future__ import annotations

import argparse
import shlex
import signal
import sys
from pathlib import Path

__all__ = ["register"]

_BUDGETS = ("tiny", "small", "full")


def _humans(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(t) for t in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated crowd sizes like 5,10,15, got {text!r}"
        ) from None
    if any(v < 1 for v in values) or len(set(values)) != len(values):
        raise argparse.ArgumentTypeError(
            f"expected distinct crowd sizes >= 1 like 5,10,15, got {text!r}"
        )
    return values


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return v


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "experiment",
        help="the paper's experiment as one command: train, evaluate, report",
        description="Experiments made of many runs, resumable, with a report.",
    )
    sub = p.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)
    q = sub.add_parser(
        "paper",
        help="train CADRL, SARL, RGL, RGL-MP, APL, FAPL; evaluate them and ORCA; write "
        "DIR/report.md",
        description=(
            "Train CADRL, SARL, RGL and RGL's model-predictive variant (d=2, w=2) (CrowdNav's "
            "IL + RL, honest look-ahead) and APL and "
            "FAPL (synthetic rater) per crowd size, evaluate them and ORCA on the same unseen "
            "test cases, and write DIR/report.md (the paper's Table 1 and Fig. 5 beside its "
            "own numbers, learning curves, CPU, seeds, wall times), DIR/results.json and PNG "
            "plots. Each run lives in DIR/runs/<method>-<humans>/. Run the same command again "
            "to resume: finished runs are skipped, APL/FAPL training resumes from its "
            "checkpoint, an unfinished baseline training starts again. Ctrl-C stops cleanly. "
            "With --url the runs are jobs of that service instead, spread over its workers "
            "(fapl worker): DIR must then be shared with every worker at the same path (one "
            "machine, or a shared filesystem); a worker that cannot reach it fails the job "
            "saying so."
        ),
    )
    q.add_argument(
        "--budget",
        required=True,
        choices=_BUDGETS,
        help="full: the paper's counts (days); small: under 2 hours on 2 cores; tiny: seconds "
        "per run, for tests (docs/experiment.md lists each budget's counts)",
    )
    q.add_argument("--out", type=Path, required=True, metavar="DIR", help="experiment directory")
    q.add_argument("--seed", type=_seed, default=0, help="seed of every training run (0)")
    q.add_argument(
        "--humans",
        type=_humans,
        default=None,
        metavar="N,N,...",
        help="crowd sizes (default: the budget's; full and small 5,10,15)",
    )
    q.add_argument(
        "--url",
        default=None,
        help="run each unfinished run as an experiment-run job of the labelling service at "
        "URL, spread over its workers (fapl worker; docs/experiment.md); waits for them, "
        "then writes the report. Jobs already queued or running for a run are reused. DIR "
        "must be the same directory for this host and the workers (same path, shared "
        "filesystem). Default: every run here, one after the other",
    )
    q.add_argument(
        "--token-file",
        type=Path,
        default=None,
        metavar="FILE",
        help="with --url: file holding an operator or admin token (else env FAPL_TOKEN)",
    )
    p.set_defaults(handler=_paper)


def _sigterm(signum, frame):  # SIGTERM stops like Ctrl-C (train() has its own while it runs)
    raise KeyboardInterrupt


def _paper(args: argparse.Namespace) -> int:
    from trainer.experiment.budgets import BUDGETS

    budget = BUDGETS[args.budget]
    argv = getattr(args, "argv", None)
    command = shlex.join(["fapl", *argv]) if argv is not None else "fapl experiment paper"
    if args.url is None:
        if args.token_file is not None:
            print("fapl experiment: error: --token-file goes with --url", file=sys.stderr)
            return 2
        return _run(args, budget, command, None)
    from server.client import ApiClient, ApiError, ApiUnreachable
    from trainer.worker import read_token

    token = read_token(args.token_file, "fapl experiment")
    if not token:
        print(
            "fapl experiment: error: --url needs an operator token: give --token-file or set "
            "FAPL_TOKEN",
            file=sys.stderr,
        )
        return 2
    with ApiClient(args.url, token) as api:
        try:
            me = api.me()
        except (ApiError, ApiUnreachable) as exc:
            print(f"fapl experiment: error: the service at {args.url}: {exc}", file=sys.stderr)
            return 2
        if not me.has_role("operator"):
            print(
                f"fapl experiment: error: the token is {me.name!r}'s, a {me.role}: submitting "
                "jobs takes an operator or admin token",
                file=sys.stderr,
            )
            return 2
        return _run(args, budget, command, api)


def _run(args: argparse.Namespace, budget, command: str, api) -> int:
    from trainer.experiment.jobs import RunFailed
    from trainer.experiment.paper import ExperimentMismatch, run_experiment

    refused: tuple[type[Exception], ...] = ()
    if api is not None:
        from server.client import ApiError

        refused = (ApiError,)

    def say(line: str) -> None:
        print(line, flush=True)

    previous = signal.signal(signal.SIGTERM, _sigterm)
    try:
        run_experiment(
            args.out, budget, humans=args.humans, seed=args.seed, command=command, say=say, api=api
        )
    except ExperimentMismatch as exc:
        print(f"fapl experiment: error: {exc}", file=sys.stderr)
        return 2
    except RunFailed as exc:
        print(
            f"fapl experiment: error: {exc}\nThe other runs' jobs stay queued or running on "
            f"the workers. Fix the cause, then run the same command again: finished runs are "
            f"skipped, queued and running jobs reused, the failed run submitted again:\n"
            f"  {command}",
            file=sys.stderr,
        )
        return 1
    except refused as exc:  # e.g. 403: the service will not take the jobs
        print(
            f"fapl experiment: error: the service at {args.url}: {exc}; the jobs submitted so "
            f"far stay queued (the same command again reuses them)",
            file=sys.stderr,
        )
        return 1
    except KeyboardInterrupt:
        if api is not None:
            print(
                f"fapl experiment: stopped waiting. The runs' jobs stay queued or running on "
                f"the service's workers; run the same command again to wait for them and "
                f"write the report (finished runs are skipped, queued and running jobs "
                f"reused, none submitted twice):\n  {command}",
                file=sys.stderr,
            )
            return 130
        print(
            f"fapl experiment: stopped. Finished runs are kept and an interrupted APL/FAPL "
            f"training has its checkpoint; run the same command again to continue:\n  {command}",
            file=sys.stderr,
        )
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    return 0
