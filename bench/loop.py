"""Benchmark: the whole loop -- a FAPL run labelled through the real service (issue 11).

Run with ``python bench/loop.py`` (``make bench``); prints ONE JSON object on stdout
(progress on stderr). Two FAPL runs of the same config and seed on the 5-human ``fapl``
preset:

1. **alone**: the in-process synthetic rater (``rater="synthetic"``), the trainer by itself;
2. **with the service**: ``fapl serve`` on a brand-new PostgreSQL database (``--db-url``,
   default the local test server; ``sqlite`` for a SQLite file), ``--raters`` synthetic
   rater processes (``fapl rate --synthetic N``, deterministic, each with its own account)
   labelling through the HTTP API, and the trainer with ``rater="service"`` publishing its
   pairs to the store, asking them of the service, polling the judgements back (K = 1).

Reported: ``labels_per_min`` (judgements per minute while a round was out: all
judgements over the summed ``charts/pref_wait_s``), the trainer's environment steps and
updates per second in both runs (``charts/SPS`` / ``charts/updates_per_s``, the training
loop's own rates), ``service_overhead`` = 1 - with / alone of the update rate (target
<= 0.10), and the final evaluation of both (success rate and discomfort frequency on the
same ``--eval-episodes`` test cases; one seed each, so they agree only up to the run-to-run
spread that different pairs bring: the service run's pairs depend on when raters answer).

Budgets: ``--budget small`` (the default: 200 episodes, 20 demonstrations, 40 of curious
exploration, 100 labels in rounds of 20; about 10-20 minutes on the 2-core dev machine);
``--budget quick`` (a smoke run of a few minutes). The CPU is named in the JSON; the
machine is shared, so read the two runs' rates as a ratio measured in the same run.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

BUDGETS = {
    "small": dict(
        episodes=200, demos=20, exploration_episodes=40, temporary_episodes=10, labels=100,
        labels_per_round=20, round_every=1500, eval_episodes=50,
    ),
    "quick": dict(
        episodes=60, demos=4, exploration_episodes=10, temporary_episodes=3, labels=20,
        labels_per_round=10, round_every=400, eval_episodes=10, learning_starts=256,
        updates_per_step=0.25,
    ),
}  # fmt: skip
DEFAULT_PG = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


def log(msg: str) -> None:
    print(f"[bench/loop] {msg}", file=sys.stderr, flush=True)


def _bench_server():
    """bench/server.py's service helpers (its module name would shadow the server package)."""
    spec = importlib.util.spec_from_file_location("bench_server", REPO / "bench" / "server.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_server"] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _last(run_dir: Path, key: str) -> float | None:
    from trainer.logging import read_metrics

    values = [v for _, k, v in read_metrics(run_dir) if k == key]
    return values[-1] if values else None


def _sum(run_dir: Path, key: str) -> float:
    from trainer.logging import read_metrics

    return sum(v for _, k, v in read_metrics(run_dir) if k == key)


def _config(args: argparse.Namespace, out: Path, **extra):
    from trainer.config import TrainConfig

    budget = dict(BUDGETS[args.budget])
    return TrainConfig(
        algo="fapl",
        humans=5,
        seed=args.seed,
        eval_every=budget["episodes"],  # one evaluation, at the end
        first_eval_at=0,
        progress_every=60.0,
        log_every=100,
        tensorboard=False,
        out=str(out),
        **budget,
        **extra,
    )


def _run(cfg) -> dict:
    from trainer.train import train

    started = time.perf_counter()
    result = train(cfg)
    wall = time.perf_counter() - started
    out = Path(cfg.out)
    ev = result.final_eval or {}
    return {
        "wall_s": round(wall, 1),
        "updates": result.num_updates,
        "sps": _last(out, "charts/SPS"),
        "updates_per_s": _last(out, "charts/updates_per_s"),
        "success_rate": ev.get("success_rate"),
        "discomfort_frequency": ev.get("discomfort_frequency"),
        "judgements": _last(out, "charts/pref_judgements"),
        "wait_s": _sum(out, "charts/pref_wait_s"),
        "rounds": _last(out, "charts/pref_rounds"),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--budget", choices=sorted(BUDGETS), default="small")
    p.add_argument("--db-url", default=os.environ.get("FAPL_TEST_POSTGRES_URL", DEFAULT_PG))
    p.add_argument("--raters", type=int, default=5, help="synthetic rater processes (5)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    from fapl.machine import cpu_info

    bs = _bench_server()
    work = Path(tempfile.mkdtemp(prefix="fapl-bench-loop-"))
    log(f"budget {args.budget}: {BUDGETS[args.budget]}; work in {work}")

    log("run 1/2: FAPL with the in-process synthetic rater ...")
    alone = _run(_config(args, work / "alone"))
    log(f"  alone: {alone}")

    database = None
    if args.db_url == "sqlite":
        db_url, backend = f"sqlite:///{work / 'fapl.sqlite3'}", "sqlite"
    else:
        database = bs.PostgresDatabase(args.db_url)
        db_url, backend = database.url, "postgresql"
    store = work / "store"
    store.mkdir()
    served = raters = None
    raters_log = open(work / "raters.log", "w")  # noqa: SIM115 - closed in finally
    try:
        bs.run_fapl("db", "upgrade", "--db", db_url)
        admin = json.loads(
            bs.run_fapl("raters", "add", "bench-admin", "--role", "admin", "--json", "--db", db_url)
            .stdout
        )["token"]  # fmt: skip
        token_file = work / "admin-token"
        token_file.write_text(admin)
        served = bs.Served(db_url, store, work / "serve.log", ["--no-upgrade"])
        from server.client import ApiClient

        with ApiClient(served.base_url, admin) as api:
            run_id = api.create_job("fapl", {"note": "bench/loop.py"}).id
        raters = subprocess.Popen(
            [sys.executable, "-m", "fapl", "rate", "--synthetic", str(args.raters), "--url",
             served.base_url, "--token-file", str(token_file), "--poll", "0.5"],
            stdout=raters_log, stderr=subprocess.STDOUT, cwd=REPO,
        )  # fmt: skip
        log(f"run 2/2: FAPL through the service ({backend}, {args.raters} rater processes) ...")
        os.environ["FAPL_TOKEN"] = admin
        with_service = _run(
            _config(
                args,
                work / "service",
                rater="service",
                service_url=served.base_url,
                service_run=run_id,
                service_store=str(store),
                poll_every=0.5,
            )
        )
        log(f"  with the service: {with_service}")
    finally:
        if raters is not None and raters.poll() is None:
            raters.send_signal(signal.SIGINT)
            raters.wait(timeout=30)
        raters_log.close()
        if served is not None:
            served.stop()
        if database is not None:
            database.drop()

    def ratio(a, b):
        return None if not a or b is None else round(1.0 - b / a, 3)

    wait_min = with_service["wait_s"] / 60
    report = {
        "benchmark": "loop",
        "budget": args.budget,
        "config": BUDGETS[args.budget],
        "backend": backend,
        "raters": args.raters,
        "seed": args.seed,
        "labels_per_min": None
        if not wait_min
        else round((with_service["judgements"] or 0) / wait_min, 1),
        "trainer_sps_alone": alone["sps"],
        "trainer_sps_with_service": with_service["sps"],
        "trainer_updates_per_s_alone": alone["updates_per_s"],
        "trainer_updates_per_s_with_service": with_service["updates_per_s"],
        "service_overhead": ratio(alone["updates_per_s"], with_service["updates_per_s"]),
        "service_overhead_target": 0.10,
        "success_rate": with_service["success_rate"],
        "success_rate_in_process": alone["success_rate"],
        "discomfort_frequency": with_service["discomfort_frequency"],
        "discomfort_frequency_in_process": alone["discomfort_frequency"],
        "rounds": with_service["rounds"],
        "judgements": with_service["judgements"],
        "round_wait_s_total": round(with_service["wait_s"], 1),
        "wall_s_alone": alone["wall_s"],
        "wall_s_with_service": with_service["wall_s"],
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "command": "python bench/loop.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        **cpu_info(),
    }
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
