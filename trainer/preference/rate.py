"""``fapl rate --synthetic N``: N synthetic raters labelling through the service's HTTP API.

Each rater is its own process with its own rater account and token, and does exactly what
a person in the browser does: lease the next pair (``POST /pairs/next``), read both
segments' *rater view* (``GET /segments/{id}/records``: what the replay draws, never a
reward), decide, and submit the judgement in the pair's display order. The decision is
:class:`trainer.preference.raters.SyntheticRater` on the ground-truth social score
(:mod:`trainer.preference.score`) with B-Pref's knobs from the command line; a skipped pair
is released for others and not asked for again by that rater.

Accounts: with an admin token (``--token-file``, default ``runs/admin-token``) the command
creates N rater accounts named ``synthetic-<seed>-<i>`` (a suffix when the name is taken).
Rater ``i`` draws from ``numpy.random.default_rng([seed, i])``: the same seed and the same
pairs give the same labels. It runs until ``--labels`` judgements per rater are stored, or
nothing was offered for ``--idle-exit`` seconds (default: keep waiting for new pairs), or
Ctrl-C. While the service is unreachable or answers 503 (its database is down), each rater
waits and retries, keeping the pair and the judgement it holds.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["RaterProcessConfig", "rate_loop", "register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "rate",
        help="synthetic raters labelling pairs through the service's API",
        description="Start N synthetic raters, each a process with its own rater account, "
        "labelling pairs through the HTTP API exactly as people do (rater view only), with "
        "B-Pref's rater knobs.",
    )
    p.add_argument("--synthetic", type=int, required=True, metavar="N", help="raters (N >= 1)")
    p.add_argument(
        "--url",
        default=os.environ.get("FAPL_URL", "http://127.0.0.1:8000"),
        help="the service's base URL (env FAPL_URL; default http://127.0.0.1:8000)",
    )
    p.add_argument(
        "--token-file",
        type=Path,
        default=Path("runs/admin-token"),
        help="an admin token, to create the raters' accounts (runs/admin-token)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the raters' draws (0)")
    p.add_argument(
        "--beta", type=float, default=math.inf, help="rationality; inf = deterministic (inf)"
    )
    p.add_argument("--gamma", type=float, default=1.0, help="myopic discount in (0, 1] (1)")
    p.add_argument("--mistake", type=float, default=0.0, help="probability of a flip (0)")
    p.add_argument(
        "--tie", type=float, default=0.0, help="returns closer than this are equal: 0.5 (0)"
    )
    p.add_argument(
        "--skip",
        type=float,
        default=-math.inf,
        help="skip a pair when neither return exceeds this (-inf: never)",
    )
    p.add_argument("--labels", type=int, default=None, help="stop each rater after this many")
    p.add_argument(
        "--idle-exit",
        type=float,
        default=None,
        metavar="S",
        help="stop a rater after S seconds without a pair (default: wait for new ones)",
    )
    p.add_argument("--poll", type=float, default=2.0, help="seconds between asks when idle (2)")
    p.add_argument(
        "--wait", type=float, default=60.0, help="seconds to wait for the service to answer (60)"
    )
    p.add_argument("--think-ms", type=int, default=0, help="pause before each answer, ms (0: none)")
    # started by fapl run: stop every rater when fapl run is gone
    p.add_argument("--exit-with-parent", action="store_true", help=argparse.SUPPRESS)
    p.set_defaults(handler=_handle)


@dataclass(frozen=True)
class RaterProcessConfig:
    """What one rater process needs (picklable: it crosses a process boundary)."""

    index: int
    name: str
    token: str
    url: str
    seed: int
    knobs: dict[str, float]
    labels: int | None
    idle_exit: float | None
    poll: float
    think_ms: int


def _say(message: str) -> None:
    print(f"fapl rate: {message}", flush=True)


def rate_loop(cfg: RaterProcessConfig, api: Any | None = None) -> int:
    """One synthetic rater's loop (module docstring); returns the judgements it stored
    (also when stopped with Ctrl-C / SIGINT, after the pair in hand).

    While the service does not answer or answers 503 (its database is stopped or
    restarting), the rater waits ``cfg.poll`` seconds and asks again, holding the pair it
    leased and the judgement it made: once the service is back, the same judgement is
    submitted (an identical repeat is stored once), never a new draw.
    """
    import numpy as np

    from server.client import TRANSIENT, ApiClient, Conflict
    from trainer.preference.raters import RaterKnobs, SyntheticRater
    from trainer.preference.score import step_scores

    rater = SyntheticRater(cfg.name, RaterKnobs(**cfg.knobs))
    rng = np.random.default_rng([cfg.seed, cfg.index])
    own = api is None
    api = api if api is not None else ApiClient(cfg.url, cfg.token)
    stored, skipped = 0, set()
    idle_since = time.monotonic()
    waiting = False

    def patiently(call: Any, *args: Any) -> Any:
        """``call(*args)``, sent again every ``cfg.poll`` s while the service cannot answer."""
        nonlocal waiting
        while True:
            try:
                answer = call(*args)
            except TRANSIENT as exc:
                if not waiting:
                    _say(f"{cfg.name}: the service cannot answer ({exc}); retrying")
                    waiting = True
                time.sleep(cfg.poll)
                continue
            if waiting:
                _say(f"{cfg.name}: the service answers again")
                waiting = False
            return answer

    try:
        while cfg.labels is None or stored < cfg.labels:
            pair = patiently(api.next_pair)
            if pair is None or pair.query_id in skipped:
                if cfg.idle_exit is not None and time.monotonic() - idle_since > cfg.idle_exit:
                    break
                time.sleep(cfg.poll)
                continue
            started = time.monotonic()
            scores_a = step_scores(patiently(api.segment_steps, pair.segment_a.id))
            scores_b = step_scores(patiently(api.segment_steps, pair.segment_b.id))
            preference = rater.label(scores_a, scores_b, rng)
            if cfg.think_ms:
                time.sleep(cfg.think_ms / 1000)
            if preference is None:  # B-Pref's skip: both segments uninformative
                skipped.add(pair.query_id)
                patiently(api.release, pair.query_id)
                continue
            ms = int((time.monotonic() - started) * 1000)
            try:
                patiently(api.submit, pair.query_id, preference, pair.display_order, ms)
            except Conflict as exc:  # the lease ran out meanwhile: the pair went elsewhere
                _say(f"{cfg.name}: pair {pair.query_id} not stored ({exc.detail})")
                continue
            stored += 1
            idle_since = time.monotonic()
            if stored % 25 == 0:
                _say(f"{cfg.name}: {stored} judgements stored")
    finally:
        if own:
            api.close()
    return stored


def _child(cfg: RaterProcessConfig, results: Any) -> None:  # pragma: no cover - subprocess
    from fapl.process import exit_with_parent

    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM stops like Ctrl-C
    exit_with_parent()  # fapl rate killed with -9: no rater labels on alone
    try:
        results.put((cfg.name, rate_loop(cfg)))
    except KeyboardInterrupt:  # stopped mid-pair: what it stored is in the service
        results.put((cfg.name, None))


def _handle(args: argparse.Namespace) -> int:
    from server.client import ApiClient, ApiError, ApiUnreachable, Conflict
    from trainer.preference.raters import RaterKnobs

    if args.synthetic < 1:
        print("fapl rate: --synthetic must be >= 1", file=sys.stderr)
        return 2
    try:
        knobs = RaterKnobs(
            beta=args.beta,
            gamma=args.gamma,
            mistake=args.mistake,
            tie_threshold=args.tie,
            skip_threshold=args.skip,
        ).to_dict()
    except ValueError as exc:
        print(f"fapl rate: {exc}", file=sys.stderr)
        return 2
    try:
        admin = args.token_file.read_text().strip()
    except OSError as exc:
        print(f"fapl rate: cannot read --token-file: {exc}", file=sys.stderr)
        return 2
    configs = []
    with ApiClient(args.url, admin) as api:
        deadline = time.monotonic() + args.wait
        while True:  # a service that is still starting (fapl run starts us beside it)
            try:
                api.health()
                break
            except ApiUnreachable as exc:
                if time.monotonic() > deadline:
                    print(f"fapl rate: no service at {args.url}: {exc}", file=sys.stderr)
                    return 1
                time.sleep(0.5)
        for i in range(args.synthetic):
            base, k = f"synthetic-{args.seed}-{i}", 1
            while True:
                name = base if k == 1 else f"{base}-{k}"
                try:
                    created = api.create_rater(name, "rater")
                    break
                except Conflict:
                    k += 1
                except ApiError as exc:
                    print(f"fapl rate: cannot create rater {name!r}: {exc}", file=sys.stderr)
                    return 1
            configs.append(
                RaterProcessConfig(
                    index=i,
                    name=name,
                    token=created.token,
                    url=args.url,
                    seed=args.seed,
                    knobs=knobs,
                    labels=args.labels,
                    idle_exit=args.idle_exit,
                    poll=args.poll,
                    think_ms=args.think_ms,
                )
            )
    _say(f"{len(configs)} synthetic raters ({', '.join(c.name for c in configs)}) on {args.url}")
    ctx = multiprocessing.get_context("spawn")
    results = ctx.Queue()
    procs = [ctx.Process(target=_child, args=(c, results), name=c.name) for c in configs]

    def interrupted(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupted)
    if args.exit_with_parent:
        from fapl.process import exit_with_parent

        exit_with_parent()
    try:  # a Ctrl-C while the raters start must stop those already started too
        for proc in procs:
            proc.start()
        for proc in procs:
            proc.join()
        stopped = False
    except KeyboardInterrupt:  # stop every rater: each finishes (or drops) its current pair
        stopped = True
        for proc in procs:  # SIGTERM, which a rater takes as Ctrl-C: SIGINT may be ignored
            if proc.is_alive() and proc.pid is not None:  # (a shell's background job)
                os.kill(proc.pid, signal.SIGTERM)
        for proc in procs:
            if proc.pid is None:  # never started
                continue
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=5)
    counts: dict[str, int | None] = {}
    for _ in procs:
        try:
            name, n = results.get(timeout=5)
        except Exception:  # a rater that died without reporting (queue.Empty)
            break
        counts[name] = n
    total = sum(n or 0 for n in counts.values())
    _say(f"stored {total} judgements: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    if stopped:
        return 130
    return 0 if all(p.exitcode == 0 for p in procs) else 1
