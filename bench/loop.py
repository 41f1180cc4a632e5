"""Benchmark: the whole loop -- a FAPL run labelled through the real service (issue 11).

Run with ``python bench/loop.py`` (``make bench``); prints ONE JSON object on stdout
(progress on stderr). For each seed, two FAPL runs of the same config on the 5-human
``fapl`` preset:

1. **alone**: the in-process synthetic rater (``rater="synthetic"``), the trainer by itself;
2. **with the service**: ``fapl serve`` on a brand-new PostgreSQL database (``--db-url``,
   default the local test server; ``sqlite`` for a SQLite file), ``--raters`` synthetic
   rater processes (``fapl rate --synthetic N``, deterministic, each with its own account)
   labelling through the HTTP API, and the trainer with ``rater="service"`` publishing its
   pairs to the store, asking them of the service, polling the judgements back (K = 1),
   training on while a round is out (one service and one set of raters for all seeds,
   one job per run).

The two runs of a seed take turns going first (seed order), so a drift in the machine's
load does not favour one. Reported: ``labels_per_min`` (judgements per minute while a
round was out: all judgements over the summed ``charts/pref_wait_s``), the trainer's
environment steps and updates per second in both runs (``charts/SPS`` /
``charts/updates_per_s``, the training loop's own rates), ``service_overhead`` = the median
over seeds of 1 - with / alone of the update rate (target <= 0.10), and the final
evaluation of every run on the same ``eval_episodes`` unseen test cases (cases 1000..,
never a training reset): ``success_rate`` / ``discomfort_frequency`` (with the service) and
``*_in_process`` (alone) are means over the seeds, ``*_std`` their spread, ``*_per_seed``
the runs. The service run's pairs depend on when raters answer (training goes on while a
round is out), so the two agree only up to the spread between seeds: ``agree`` says, per
metric, whether the difference of the means is within the larger of the two standard
deviations over seeds; ``labels_used`` shows both used the same labels.

Budgets: ``--budget small`` (the default: ``bench/feedback.py``'s part-2 FAPL run at
small -- 50 demonstrations, 16 episodes of curious exploration, 1,500 labels in rounds of
250, a 64-wide SAC -- with 50 more episodes, so the service run's later rounds, which
wait for the raters, also fit; 2 seeds, 100 test cases; about 17 minutes on the idle 2-core
dev machine, about 8 1/2 per seed: ``--seeds 0,1,2`` for three); ``--budget quick`` (a smoke run of a few minutes, one seed, which learns
nothing). The CPU is named in the JSON; the machine is shared, so read the two runs' rates
as a ratio measured in the same run.
"""

from __future__ import annotations

import argparse
import functools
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

#: ``small``: the TrainConfig overrides on top of bench/feedback.py's part-2 FAPL config at
#: small; ``quick``: the whole config (on TrainConfig's defaults).
BUDGETS = {
    "small": dict(episodes=16 + 160, eval_episodes=100),
    "quick": dict(
        episodes=60, demos=4, exploration_episodes=10, temporary_episodes=3, labels=20,
        labels_per_round=10, round_every=400, eval_episodes=10, learning_starts=256,
        updates_per_step=0.25,
    ),
}  # fmt: skip
SEEDS = {"small": "0,1", "quick": "0"}
DEFAULT_PG = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


def log(msg: str) -> None:
    print(f"[bench/loop] {msg}", file=sys.stderr, flush=True)


@functools.cache  # loaded once: _config asks for bench/feedback.py for every run
def _bench_module(name: str):
    """bench/<name>.py as a module (its file name may shadow a package: bench/server.py)."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", REPO / "bench" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[f"bench_{name}"] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _last(run_dir: Path, key: str) -> float | None:
    from trainer.logging import read_metrics

    values = [v for _, k, v in read_metrics(run_dir) if k == key]
    return values[-1] if values else None


def _sum(run_dir: Path, key: str) -> float:
    from trainer.logging import read_metrics

    return sum(v for _, k, v in read_metrics(run_dir) if k == key)


def _config(budget: str, seed: int, out: Path, **extra):
    from trainer.config import TrainConfig
    from trainer.experiment.budgets import TEST_FIRST_CASE

    common = dict(
        humans=5,
        seed=seed,
        eval_every=BUDGETS[budget]["episodes"],  # one evaluation, at the end
        first_eval_at=0,
        eval_first_case=TEST_FIRST_CASE,
        progress=True,
        progress_every=60.0,
        log_every=100,
        tensorboard=False,
        out=str(out),
    )
    if budget == "small":
        base = _bench_module("feedback").policy_config("small", "fapl", 5, seed, str(out))
        return base.replace(**BUDGETS[budget], **common, **extra)
    return TrainConfig(algo="fapl", **BUDGETS[budget], **common, **extra)


def _round(value: float | None, digits: int = 2) -> float | None:
    return None if value is None else round(value, digits)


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
        "sps": _round(_last(out, "charts/SPS")),
        "updates_per_s": _round(_last(out, "charts/updates_per_s")),
        "success_rate": ev.get("success_rate"),
        "discomfort_frequency": _round(ev.get("discomfort_frequency"), 4),
        "judgements": _last(out, "charts/pref_judgements"),
        "wait_s": _sum(out, "charts/pref_wait_s"),
        "rounds": _last(out, "charts/pref_rounds"),
        "labels_used": _last(out, "charts/pref_labels"),
    }


def _stats(values: list) -> tuple[float | None, float | None]:
    """Mean and (population) standard deviation over seeds, None when a run had none."""
    import numpy as np

    if not values or any(v is None for v in values):
        return None, None
    return round(float(np.mean(values)), 4), round(float(np.std(values)), 4)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--budget", choices=sorted(BUDGETS), default="small")
    p.add_argument("--db-url", default=os.environ.get("FAPL_TEST_POSTGRES_URL", DEFAULT_PG))
    p.add_argument("--raters", type=int, default=5, help="synthetic rater processes (5)")
    p.add_argument("--seeds", help="comma-separated seeds (small: 0,1; quick: 0)")
    args = p.parse_args(argv)
    seeds = [int(x) for x in (args.seeds or SEEDS[args.budget]).split(",")]
    from fapl.machine import cpu_info

    bs = _bench_module("server")
    work = Path(tempfile.mkdtemp(prefix="fapl-bench-loop-"))
    started = time.perf_counter()
    log(f"budget {args.budget}, seeds {seeds}: {BUDGETS[args.budget]}; work in {work}")

    database = None
    if args.db_url == "sqlite":
        db_url, backend = f"sqlite:///{work / 'fapl.sqlite3'}", "sqlite"
    else:
        database = bs.PostgresDatabase(args.db_url)
        db_url, backend = database.url, "postgresql"
    store = work / "store"
    store.mkdir()
    served = raters = None
    alone: dict[int, dict] = {}
    with_service: dict[int, dict] = {}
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

        raters = subprocess.Popen(
            [sys.executable, "-m", "fapl", "rate", "--synthetic", str(args.raters), "--url",
             served.base_url, "--token-file", str(token_file), "--poll", "0.5"],
            stdout=raters_log, stderr=subprocess.STDOUT, cwd=REPO,
        )  # fmt: skip
        os.environ["FAPL_TOKEN"] = admin

        def run_alone(seed: int) -> None:
            log(f"seed {seed}: FAPL with the in-process synthetic rater ...")
            alone[seed] = _run(_config(args.budget, seed, work / f"alone-{seed}"))
            log(f"  alone: {alone[seed]}")

        def run_served(seed: int) -> None:
            with ApiClient(served.base_url, admin) as api:
                run_id = api.create_job("fapl", {"note": f"bench/loop.py seed {seed}"}).id
            log(f"seed {seed}: FAPL through the service ({backend}, {args.raters} raters) ...")
            cfg = _config(
                args.budget,
                seed,
                work / f"service-{seed}",
                rater="service",
                service_url=served.base_url,
                service_run=run_id,
                service_store=str(store),
                poll_every=0.5,
                end_wait=600.0,  # the last round's labels count, as in process
            )
            with_service[seed] = _run(cfg)
            log(f"  with the service: {with_service[seed]}")

        for k, seed in enumerate(seeds):  # the two runs take turns going first
            for run in (run_alone, run_served) if k % 2 == 0 else (run_served, run_alone):
                run(seed)
    finally:
        if raters is not None and raters.poll() is None:
            # SIGTERM: fapl rate takes it as Ctrl-C, and a background job ignores SIGINT
            raters.send_signal(signal.SIGTERM)
            try:
                raters.wait(timeout=30)
            except subprocess.TimeoutExpired:  # the report matters more than a clean exit
                log("the raters did not stop within 30 s of SIGTERM: killed")
                raters.kill()
                raters.wait()
        raters_log.close()
        if served is not None:
            served.stop()
        if database is not None:
            database.drop()

    def ratio(a, b):
        return None if not a or b is None else round(1.0 - b / a, 3)

    def per_seed(runs: dict[int, dict], key: str) -> list:
        return [runs[s][key] for s in seeds]

    import numpy as np

    overheads = [ratio(alone[s]["updates_per_s"], with_service[s]["updates_per_s"]) for s in seeds]
    wait_min = sum(with_service[s]["wait_s"] for s in seeds) / 60
    judgements = sum(with_service[s]["judgements"] or 0 for s in seeds)
    report = {
        "benchmark": "loop",
        "budget": args.budget,
        "config": BUDGETS[args.budget],
        "backend": backend,
        "raters": args.raters,
        "seeds": seeds,
        "labels_per_min": None if not wait_min else round(judgements / wait_min, 1),
        "trainer_sps_alone": per_seed(alone, "sps"),
        "trainer_sps_with_service": per_seed(with_service, "sps"),
        "trainer_updates_per_s_alone": per_seed(alone, "updates_per_s"),
        "trainer_updates_per_s_with_service": per_seed(with_service, "updates_per_s"),
        "service_overhead_per_seed": overheads,
        "service_overhead": None if None in overheads else round(float(np.median(overheads)), 3),
        "service_overhead_target": 0.10,
    }
    agree = {}
    for key in ("success_rate", "discomfort_frequency"):
        served_mean, served_std = _stats(per_seed(with_service, key))
        alone_mean, alone_std = _stats(per_seed(alone, key))
        report[key] = served_mean
        report[f"{key}_std"] = served_std
        report[f"{key}_per_seed"] = per_seed(with_service, key)
        report[f"{key}_in_process"] = alone_mean
        report[f"{key}_in_process_std"] = alone_std
        report[f"{key}_in_process_per_seed"] = per_seed(alone, key)
        agree[key] = (
            None
            if served_mean is None or alone_mean is None or len(seeds) < 2
            else bool(abs(served_mean - alone_mean) <= max(served_std, alone_std))
        )
    report.update(
        {
            "agree": agree,
            "labels_used": per_seed(with_service, "labels_used"),
            "labels_used_in_process": per_seed(alone, "labels_used"),
            "rounds": per_seed(with_service, "rounds"),
            "judgements": per_seed(with_service, "judgements"),
            "round_wait_s_total": round(wait_min * 60, 1),
            "wall_s_alone": per_seed(alone, "wall_s"),
            "wall_s_with_service": per_seed(with_service, "wall_s"),
            "wall_s": round(time.perf_counter() - started, 1),
            "date": datetime.now(UTC).isoformat(timespec="seconds"),
            "command": "python bench/loop.py "
            + " ".join(argv if argv is not None else sys.argv[1:]),
            **cpu_info(),
        }
    )
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
