"""``fapl run``: the main job on the embedded defaults (what ``make run`` starts).

One command that leaves a newcomer with a working service to look at and label:

1. migrates the SQLite database (default ``runs/fapl.sqlite3``) and opens the local MCAP
   segment store (default ``runs/store``);
2. on first use, creates an admin account and prints its one-time token (also written,
   readable only by you, to ``<dir>/admin-token``);
3. if no pair is registered yet, simulates a few short episodes of the paper's scenario
   with two robot behaviours (ORCA and a straight-line walker), cuts them into segments of
   35 steps (the paper's segment length), writes them to the store and registers pairs of
   them as queries, marking "collision vs clean" pairs as gold (the first run in a checkout
   also compiles the simulator's kernels, cached in its ``__pycache__`` for later runs);
4. if it is not there yet, writes an animation of one episode
   (``<dir>/run-demo/episode.gif``: a name of its own, so that it never replaces what
   ``fapl demo --out <dir>/demo`` wrote);
5. on first use, creates a rater account (its token in ``<dir>/rater-token``);
6. on first use, queues a small demo FAPL job (``fapl.run.DEMO_JOB``) labelled by the service's
   raters: the local worker runs it, and once its demonstrations and curious exploration
   are done (a few minutes) its pairs join the demo pairs in the raters' queue, and every
   round of judgements refits its reward (``--no-demo-job`` leaves it out);
7. starts the web UI (``fapl web``, on ``--ui-port``), a trainer worker (``fapl worker``)
   and ``fapl serve`` on those defaults, and prints two links into the UI: the rater's
   invite link and the admin's. ``--synthetic N`` adds N synthetic raters, so the loop
   learns with nobody at the keyboard. ``--no-ui`` serves the API without the web UI; the
   worker, the demo job and the synthetic raters run all the same.

Every step is idempotent: running it again reuses the database, the store, the pairs and
the animation, and only serves.
"""

from __future__ import annotations

import argparse
import itertools
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

SEGMENT_LENGTH = 35  # the paper's segment length (about 9 s at dt = 0.25 s)
DEMO_POLICIES = ("orca", "straight")
# Where `fapl run` writes its own animation, apart from `fapl demo --out <dir>/demo`.
RUN_DEMO_DIR = "run-demo"
#: The demo FAPL job ``fapl run`` queues on first use (trainer.config.TrainConfig fields):
#: the paper's method at a demo's size -- 20 scripted demonstrations, 40 episodes of curious
#: exploration, then rounds of 10 pairs for the service's raters (one judgement each; a
#: round closes when all are judged or after 5 minutes with at least one) until 200 labels;
#: a round still out when the episodes end is waited for up to 2 minutes.
DEMO_JOB = {
    "algo": "fapl",
    "rater": "service",
    "demos": 20,
    "exploration_episodes": 40,
    "temporary_episodes": 10,
    "episodes": 1_000,
    "labels": 200,
    "labels_per_round": 10,
    "round_every": 2_000,
    "round_timeout": 300.0,
    "end_wait": 120.0,
    "eval_every": 100,
    "eval_episodes": 20,
}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "run",
        help="the main job on the defaults: migrate, seed demo pairs, serve (make run)",
        description=__doc__.split("\n\n", 1)[1] if __doc__ else None,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--dir",
        type=Path,
        default=Path("runs"),
        help="where the database, store and demo go (runs)",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1)")
    p.add_argument("--api-port", type=int, default=8000, help="HTTP port, 0 = any free (8000)")
    p.add_argument("--humans", type=int, default=5, help="humans in the demo episodes (5)")
    p.add_argument(
        "--episodes", type=int, default=4, help="demo episodes per behaviour on first use (4)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the demo episodes (0)")
    p.add_argument(
        "--ui-port",
        type=int,
        default=None,
        help="port of the web UI (8001; any free one when --api-port is 0)",
    )
    p.add_argument(
        "--no-ui",
        action="store_true",
        help="serve without the web UI (the worker and --synthetic raters still run)",
    )
    p.add_argument(
        "--synthetic",
        type=int,
        default=0,
        metavar="N",
        help="also start N synthetic raters (fapl rate) that label pairs as they arrive",
    )
    p.add_argument(
        "--no-worker",
        action="store_true",
        help="do not start the local trainer worker that runs the jobs operators launch",
    )
    p.add_argument(
        "--no-demo-job",
        action="store_true",
        help="do not queue the demo FAPL job on first use",
    )
    p.add_argument(
        "--demo-job-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="a JSON object of TrainConfig fields that change the demo job's (e.g. a "
        'smaller one: {"episodes": 60})',
    )
    p.add_argument(
        "--no-serve", action="store_true", help="prepare everything, print how to serve, exit"
    )
    p.set_defaults(handler=_run)


def _simulate(policy_name: str, humans: int, episode: int, seed: int):
    """One fapl-preset episode under a named envsim policy; returns (step records, outcome)."""
    import numpy as np

    from envsim.env import CrowdEnv
    from envsim.evaluate import make_policy

    env = CrowdEnv(preset="fapl", humans=humans)
    policy = make_policy(policy_name, env.config, seed)
    obs, _ = env.reset(seed=seed * 1000 + episode)
    policy.start(0, episode)
    records = []
    while True:
        state = env.full_state()
        batch_obs = {k: v[None] for k, v in obs.items()}
        action = np.asarray(policy(batch_obs, state.as_batch()))[0]
        obs, _, terminated, truncated, info = env.step(action)
        records.append(env.step_record)
        if terminated or truncated:
            return records, info["outcome"]


def seed_demo_pairs(
    db,
    store,
    *,
    actor_id: int,
    humans: int,
    episodes: int,
    seed: int,
    progress: Callable[[str], None] | None = None,
) -> int:
    """Simulate, store and register demo segments and pairs; returns the pairs registered.

    ``progress``, when given, is called with one line per simulated episode.
    """
    from datetime import UTC, datetime

    from server.registry import QuerySpec, SegmentSpec, register_queries, register_segments
    from server.store.segment import Segment

    segments: dict[str, list[Segment]] = {}
    for name in DEMO_POLICIES:
        segs = []
        for ep in range(episodes):
            started = time.perf_counter()
            records, outcome = _simulate(name, humans, ep, seed)
            if progress is not None:
                progress(
                    f"{name} robot, episode {ep + 1}/{episodes}: {len(records)} steps, "
                    f"{outcome} ({time.perf_counter() - started:.2f} s)"
                )
            for start in range(0, len(records) - SEGMENT_LENGTH + 1, SEGMENT_LENGTH):
                segs.append(
                    Segment.build(
                        records[start : start + SEGMENT_LENGTH],
                        run=f"demo-{name}",
                        episode=ep,
                        source="policy",
                    )
                )
        segments[name] = segs
    batch = [s for segs in segments.values() for s in segs]
    path = store.write_segments(batch)
    specs = [
        SegmentSpec(
            id=s.segment_id,
            episode=s.meta.episode,
            source=s.meta.source,
            start_step=s.meta.start_step,
            length=s.meta.length,
            store_file=path.name,
        )
        for s in batch
    ]
    queries = []
    for a, b in zip(*segments.values(), strict=False):
        collided_a, collided_b = a.meta.stats.collisions > 0, b.meta.stats.collisions > 0
        gold = collided_a != collided_b
        queries.append(
            QuerySpec(
                segment_a=a.segment_id,
                segment_b=b.segment_id,
                is_gold=gold,
                gold_preference=(0.0 if collided_a else 1.0) if gold else None,
                key=f"demo:{a.segment_id}:{b.segment_id}",
            )
        )
    # Pairs within one behaviour too, so there is something to judge beyond the gold pairs.
    for segs in segments.values():
        for a, b in itertools.pairwise(segs[::2]):
            queries.append(
                QuerySpec(
                    segment_a=a.segment_id,
                    segment_b=b.segment_id,
                    key=f"demo:{a.segment_id}:{b.segment_id}",
                )
            )
    now = datetime.now(UTC)
    with db.write() as session:
        register_segments(session, specs, actor_id=actor_id, now=now)
        register_queries(session, queries, default_required=1, actor_id=actor_id, now=now)
    return len(queries)


def _as_typed(path: Path) -> str:
    """``path`` relative to the working directory when it is under it."""
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


def fapl_command() -> str:
    """How the user can type the ``fapl`` that is running: ``fapl`` when that is the one
    on PATH, else its path (e.g. ``.venv/bin/fapl`` when the venv is not activated)."""
    here = Path(sys.executable).parent / "fapl"
    on_path = shutil.which("fapl")
    if not here.exists() or (on_path and Path(on_path).resolve() == here.resolve()):
        return "fapl"
    return _as_typed(here)


def _say(message: str) -> None:
    print(f"fapl run: {message}", flush=True)


def _run(args: argparse.Namespace) -> int:
    from sqlalchemy import func, select

    from fapl.cli import main as fapl_main
    from server.auth import create_rater
    from server.db.engine import Database
    from server.db.migrate import upgrade
    from server.db.models import Query, Rater
    from server.store import SegmentStore

    if args.humans < 0 or args.episodes < 1:
        print("fapl run: --humans must be >= 0 and --episodes >= 1", file=sys.stderr)
        return 2
    fapl = fapl_command()
    root: Path = args.dir
    root.mkdir(parents=True, exist_ok=True)
    db_path = root / "fapl.sqlite3"
    # Relative when --dir is, so that the commands printed below can be pasted as they are.
    db_url = f"sqlite:///{db_path if not db_path.is_absolute() else db_path.resolve()}"
    store_dir = root / "store"
    store_dir.mkdir(exist_ok=True)
    token_file = root / "admin-token"
    db = Database(db_url)
    try:
        _say(f"migrating the database {db_path} ...")
        revision = upgrade(db)
        _say(f"database at schema revision {revision}")
        with db.read() as session:
            admin = session.scalars(
                select(Rater).where(Rater.role == "admin").order_by(Rater.id)
            ).first()
            n_queries = session.scalar(select(func.count()).select_from(Query))
        if admin is None:
            with db.write() as session:
                admin, token = create_rater(session, "admin", "admin", via="cli")
                admin_id = admin.id
            token_file.write_text(token + "\n")
            os.chmod(token_file, 0o600)
            _say(f"created the admin account 'admin'; its token (shown once): {token}")
            _say(f"  (also in {token_file}, readable only by you)")
        else:
            admin_id = admin.id
            _say(f"admin account exists (its token is in {token_file})")
        if not n_queries:
            n_episodes = args.episodes * len(DEMO_POLICIES)
            _say(
                f"simulating {n_episodes} demo episodes ({args.humans} humans) for pairs to "
                "label (the first run in a checkout also compiles the simulator, ~20 s) ..."
            )
            started = time.perf_counter()
            store = SegmentStore(store_dir)
            n = seed_demo_pairs(
                db,
                store,
                actor_id=admin_id,
                humans=args.humans,
                episodes=args.episodes,
                seed=args.seed,
                progress=lambda line: _say("  " + line),
            )
            _say(
                f"registered {n} pairs of {SEGMENT_LENGTH}-step segments in {store_dir} "
                f"({time.perf_counter() - started:.0f} s)"
            )
        else:
            _say(f"{n_queries} pairs already registered in {db_path}")
        if not (args.no_demo_job or args.no_worker or args.no_serve):
            status = _queue_demo_job(db, admin_id, args)
            if status:
                return status
    finally:
        db.dispose()
    demo_dir = root / RUN_DEMO_DIR
    if (demo_dir / "episode.gif").exists():
        _say(f"animation of a demo episode: {demo_dir / 'episode.gif'} (from an earlier run)")
    else:
        _say(f"rendering an animation of one demo episode to {demo_dir} ...")
        demo = ["demo", "--out", str(demo_dir), "--humans", str(args.humans)]
        status = fapl_main(demo + ["--seed", str(args.seed)])
        if status:
            return status
    # Migrated above: serve need not check again.
    serve = ["serve", "--db", db_url, "--store", str(store_dir), "--host", args.host]
    serve += ["--api-port", str(args.api_port), "--no-upgrade"]
    if fapl != "fapl":
        activate = _as_typed(Path(sys.executable).parent / "activate")
        _say(f"the fapl command is {fapl}; `source {activate}` puts it on PATH")
    _say(f"add raters with: {fapl} raters add NAME --role rater --db {db_url}")
    if args.no_serve:
        _say(f"ready; serve with: {fapl} " + " ".join(serve))
        return 0
    # A port of our own choosing when asked for any: the worker, the raters and the UI need it.
    api_port = args.api_port or _free_port(args.host)
    serve[serve.index("--api-port") + 1] = str(api_port)
    if args.no_ui:
        with _worker_and_raters(args, f"http://{args.host}:{api_port}", token_file):
            _say(
                f"serving; open http://{args.host}:{api_port}/ (API docs at /docs, the admin "
                f"token in {token_file}); Ctrl-C stops"
            )
            return fapl_main(serve)
    return _serve_with_ui(args, serve, api_port, db_url, token_file, root / "rater-token")


def _queue_demo_job(db, admin_id: int, args: argparse.Namespace) -> int:
    """Queue :data:`DEMO_JOB` (changed by ``--demo-job-config``) if this database has never
    had a job; returns an exit status (2: a bad ``--demo-job-config``)."""
    import json
    from datetime import UTC, datetime

    from sqlalchemy import func, select

    from server.db.models import Run
    from server.jobs import create_job
    from trainer.config import TrainConfig

    config = {**DEMO_JOB, "humans": args.humans, "seed": args.seed}
    if args.demo_job_config is not None:
        try:
            changes = json.loads(args.demo_job_config.read_text())
        except (OSError, ValueError) as exc:
            print(f"fapl run: --demo-job-config: {exc}", file=sys.stderr)
            return 2
        if not isinstance(changes, dict):
            print("fapl run: --demo-job-config: expected a JSON object", file=sys.stderr)
            return 2
        config.update(changes)
    try:  # as the worker will build it (it fills in where the service is)
        TrainConfig.from_dict(
            {**config, "service_url": "http://x", "service_run": 1, "service_store": "x"}
        )
    except (TypeError, ValueError) as exc:
        print(f"fapl run: the demo job's config: {exc}", file=sys.stderr)
        return 2
    with db.read() as session:
        if session.scalar(select(func.count()).select_from(Run)):
            return 0
    with db.write() as session:
        run = create_job(session, "fapl", config, actor_id=admin_id, now=datetime.now(UTC))
        job_id = run.id
    _say(
        f"queued the demo FAPL job {job_id}: {config['demos']} demonstrations, "
        f"{config['exploration_episodes']} episodes of curious exploration, then rounds of "
        f"{config['labels_per_round']} pairs for the raters (up to {config['labels']} labels); "
        "the Runs tab of the admin link shows its progress"
    )
    return 0


def _free_port(host: str) -> int:
    import socket

    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def _rater_token(db_url: str, token_file: Path) -> str:
    """The demo rater's token: from ``token_file``, or a new account's (written there)."""
    if token_file.exists():
        return token_file.read_text().strip()
    from sqlalchemy import select

    from server.auth import create_rater
    from server.db.engine import Database
    from server.db.models import Rater

    db = Database(db_url)
    try:
        with db.write() as session:
            taken = set(session.scalars(select(Rater.name)))
            name = next(
                n
                for k in itertools.count(1)
                if (n := "rater" if k == 1 else f"rater-{k}") not in taken
            )
            _, token = create_rater(session, name, "rater", via="cli")
    finally:
        db.dispose()
    token_file.write_text(token + "\n")
    os.chmod(token_file, 0o600)
    _say(f"created the rater account {name!r} (its token in {token_file})")
    return token


class Supervised:
    """A child process ``fapl run`` keeps running for as long as it runs: started again if
    it exits (after 1 s, doubling up to 60 s while it keeps exiting within a minute), stopped
    with us (SIGTERM, then SIGKILL after ``stop_timeout`` s). Output goes to ``log_path``."""

    def __init__(self, what: str, command: list[str], log_path: Path, stop_timeout: float):
        self.what, self.command, self.log_path = what, command, log_path
        self.stop_timeout = stop_timeout
        self.starts = 0
        self._stop = threading.Event()
        self._proc: subprocess.Popen | None = None
        self._thread = threading.Thread(target=self._supervise, name=what, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _supervise(self) -> None:
        backoff = 1.0
        with open(self.log_path, "a") as log:
            while not self._stop.is_set():
                started = time.monotonic()
                # Its own session: a Ctrl-C in the terminal reaches fapl run, which stops
                # the child with one SIGTERM (the worker: not it and its training child at once).
                self._proc = subprocess.Popen(
                    self.command,
                    stdin=subprocess.DEVNULL,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,
                )
                self.starts += 1
                code = self._proc.wait()
                if self._stop.is_set():
                    return
                backoff = 1.0 if time.monotonic() - started > 60 else min(backoff * 2, 60.0)
                _say(f"{self.what} exited ({code}); starting again in {backoff:g} s")
                self._stop.wait(backoff)

    def stop(self) -> None:
        self._stop.set()
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=self.stop_timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        self._thread.join(timeout=5)


class LocalWorker(Supervised):
    """The embedded default's trainer worker: a ``fapl worker`` child process that runs the
    jobs operators launch (in ``ROOT/jobs``), started again if it dies, stopped with us
    (it SIGTERMs its training child, which checkpoints). Its log is ``ROOT/worker.log``."""

    def __init__(self, api_url: str, token_file: Path, root: Path) -> None:
        super().__init__(
            "the trainer worker",
            [
                sys.executable,
                "-m",
                "fapl",
                "worker",
                "--url",
                api_url,
                "--token-file",
                str(token_file),
                "--store",
                str(root / "store"),
                "--exit-with-parent",
                "--runs-dir",
                str(root / "jobs"),
            ],  # fmt: skip
            root / "worker.log",
            stop_timeout=60,
        )

    def start(self) -> None:
        _say(f"trainer worker started (jobs in {self.command[-1]}, log {self.log_path})")
        super().start()


def _serve_with_ui(
    args, serve: list[str], api_port: int, db_url: str, admin_file: Path, rater_file: Path
) -> int:
    """Start the web UI in this process (its own threads), then serve the API here (on
    ``api_port``, which ``serve`` already names)."""
    from fapl.cli import main as fapl_main
    from web.app import WebApp

    ui_port = args.ui_port if args.ui_port is not None else (8001 if args.api_port else 0)
    rater = _rater_token(db_url, rater_file)
    try:
        ui = WebApp(f"http://{args.host}:{api_port}", host=args.host, port=ui_port)
    except OSError as exc:
        print(f"fapl run: the web UI: {exc} (choose another with --ui-port)", file=sys.stderr)
        return 1
    try:
        with _worker_and_raters(args, f"http://{args.host}:{api_port}", admin_file):
            _say(f"web UI on {ui.url}")
            _say(f"  rater link: {ui.invite_link(rater)}")
            if admin_file.exists():
                _say(f"  admin link: {ui.invite_link(admin_file.read_text().strip())}")
            _say(
                f"serving; open {ui.url}/ to label, http://{args.host}:{api_port}/ for the API "
                "(docs at /docs); Ctrl-C stops"
            )
            return fapl_main(serve + ["--ui-url", ui.url, "--public-url", ui.public_url])
    finally:
        ui.stop()


@contextmanager
def _worker_and_raters(args: argparse.Namespace, api_url: str, admin_file: Path) -> Iterator[None]:
    """The local trainer worker (unless ``--no-worker``) and the ``--synthetic`` raters, for
    as long as the service runs, with or without the web UI; stopped on the way out."""
    worker = None if args.no_worker else LocalWorker(api_url, admin_file, args.dir)
    raters = None
    if args.synthetic > 0:
        # Started again if they exit (a service that did not answer within --wait; a crash):
        # each start makes its raters' accounts anew (synthetic-<seed>-<i>-2, ...). Stopped
        # with SIGTERM, which fapl rate takes as Ctrl-C (each rater ends its current pair;
        # unlike SIGINT it is never inherited ignored).
        raters = Supervised(
            "the synthetic raters",
            [sys.executable, "-m", "fapl", "rate", "--synthetic", str(args.synthetic),
             "--url", api_url, "--token-file", str(admin_file),
             "--seed", str(args.seed), "--exit-with-parent"],
            args.dir / "raters.log",
            stop_timeout=20,
        )  # fmt: skip
    try:
        if worker is not None:
            worker.start()
        if raters is not None:
            raters.start()
            _say(f"{args.synthetic} synthetic raters labelling (log {raters.log_path})")
        yield
    finally:
        if raters is not None:
            raters.stop()
        if worker is not None:
            worker.stop()
