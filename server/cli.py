"""Commands of the labelling service: ``fapl serve``, ``fapl db``, ``fapl raters`` and
``fapl export``.

Heavy imports (uvicorn, FastAPI, SQLAlchemy, pyarrow) happen inside the handlers so that
``fapl --help`` stays fast.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from collections.abc import Callable
from typing import Any

from server.settings import Settings

DB_ONLY = ("db_url", "sqlite_synchronous")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the server's subcommands to the ``fapl`` parser."""
    serve = subparsers.add_parser(
        "serve",
        help="run the labelling service (HTTP API)",
        description="Run the labelling service. Every setting can also come from the "
        "environment variable named in its help; flags win over variables.",
    )
    Settings.add_arguments(serve)
    serve.add_argument(
        "--no-upgrade",
        action="store_true",
        help="do not migrate the database on start (fail if it is not at the current schema)",
    )
    serve.set_defaults(handler=_serve)

    db = subparsers.add_parser("db", help="preference database maintenance")
    db_sub = db.add_subparsers(dest="db_command", metavar="ACTION", required=True)
    up = db_sub.add_parser("upgrade", help="create or migrate the schema to the current revision")
    up.add_argument(
        "--sql",
        action="store_true",
        help="print the SQL script that creates the schema on an empty database of --db's "
        "kind, and change nothing",
    )
    Settings.add_arguments(up, DB_ONLY)
    up.set_defaults(handler=_db_upgrade)
    cur = db_sub.add_parser("current", help="print the schema revision of the database")
    Settings.add_arguments(cur, DB_ONLY)
    cur.set_defaults(handler=_db_current)

    raters = subparsers.add_parser("raters", help="manage rater accounts and tokens")
    r_sub = raters.add_subparsers(dest="raters_command", metavar="ACTION", required=True)
    add = r_sub.add_parser("add", help="create an account and print its one-time token")
    add.add_argument("name", help="unique display name")
    add.add_argument(
        "--role", choices=("rater", "operator", "admin"), default="rater", help="(default: rater)"
    )
    add.add_argument("--json", action="store_true", help="print a JSON object instead of text")
    Settings.add_arguments(add, DB_ONLY + ("public_url",))
    add.set_defaults(handler=_raters_add)
    ls = r_sub.add_parser("list", help="list accounts")
    ls.add_argument("--json", action="store_true", help="print a JSON array instead of a table")
    Settings.add_arguments(ls, DB_ONLY)
    ls.set_defaults(handler=_raters_list)
    dis = r_sub.add_parser("disable", help="disable an account (its token stops working)")
    dis.add_argument("rater", help="id or name")
    Settings.add_arguments(dis, DB_ONLY)
    dis.set_defaults(handler=_raters_disable)

    _add_export_command(subparsers)


def _reports_errors(handler: Callable[[argparse.Namespace], int]) -> Callable:
    """Turn expected failures (bad settings, domain errors) into a message and exit code 1."""

    @functools.wraps(handler)
    def wrapper(args: argparse.Namespace) -> int:
        from server.errors import DomainError

        try:
            return handler(args)
        except (DomainError, ValueError) as exc:
            print(f"fapl: error: {exc}", file=sys.stderr)
            return 1

    return wrapper


def _open_db(settings: Settings, *, check: bool = True):
    from server.db import Database, check_schema

    db = Database(settings.db_url, sqlite_synchronous=settings.sqlite_synchronous)
    if check:
        try:
            check_schema(db)
        except Exception:
            db.dispose()
            raise
    return db


@_reports_errors
def _serve(args: argparse.Namespace) -> int:
    import gc
    import signal
    import socket
    import threading

    import uvicorn

    from server.api import create_app
    from server.db import upgrade

    settings = Settings.from_args(args)
    # A SIGTERM before uvicorn listens for it (while migrating, building the app, starting
    # up) is kept and stops the server as soon as it runs: uvicorn shuts down gracefully on
    # SIGTERM, then re-raises the signal through the handler that was installed before it,
    # so this one must not kill the process either (status 0, as `docker stop` expects).
    # A handler that only ignored it left a server that had started a moment after the
    # signal running until it was killed.
    main = threading.current_thread() is threading.main_thread()
    stop: dict[str, Any] = {"asked": False, "server": None}

    def on_sigterm(signum: int, frame: Any) -> None:
        stop["asked"] = True
        if stop["server"] is not None:
            stop["server"].should_exit = True

    if main:
        signal.signal(signal.SIGTERM, on_sigterm)
    db = _open_db(settings, check=False)
    try:
        if not args.no_upgrade:
            upgrade(db)
        app = create_app(settings, db=db)
        # Bind the socket ourselves so that --api-port 0 can report the port it got.
        family = socket.AF_INET6 if ":" in settings.host else socket.AF_INET
        # proto=IPPROTO_TCP, not 0: asyncio sets TCP_NODELAY only on sockets whose proto says
        # TCP, and accepted connections inherit it. Without it every keep-alive response
        # waits ~40 ms for the client's delayed ACK (Nagle).
        sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((settings.host, settings.api_port))
        except OSError as exc:
            sock.close()
            raise ValueError(
                f"cannot listen on {settings.host}:{settings.api_port}: {exc.strerror}"
            ) from exc
        sock.listen(2048)
        port = sock.getsockname()[1]
        where = db.url.render_as_string(hide_password=True)
        store = settings.store_dir
        if isinstance(store, str):
            from server.store.objects import redact_url

            store = redact_url(store)
        print(
            f"fapl serve: listening on http://{settings.host}:{port} "
            f"(database {where}, store {store})",
            flush=True,
        )
        config = uvicorn.Config(
            app,
            log_level="debug" if getattr(args, "verbose", False) else "info",
            access_log=bool(getattr(args, "verbose", False)),
            timeout_graceful_shutdown=5,
        )
        # Everything built so far (modules, the app, SQLAlchemy's metadata: ~10^5 objects)
        # lives as long as the process. Frozen, the cyclic GC stops traversing it: a full
        # collection otherwise paused the event loop for 50-150 ms every few seconds,
        # which was most of the p99 latency under load.
        gc.collect()
        gc.freeze()
        server = uvicorn.Server(config)
        stop["server"] = server
        server.should_exit = stop["asked"]  # a SIGTERM came already: start up, then stop
        server.run(sockets=[sock])
    finally:
        db.dispose()
    return 0


@_reports_errors
def _db_upgrade(args: argparse.Namespace) -> int:
    from server.db import current_revision, upgrade
    from server.db.engine import normalise_url
    from server.db.migrate import upgrade_sql

    settings = Settings.from_args(args)
    if args.sql:
        print(upgrade_sql(normalise_url(settings.db_url).get_backend_name()), end="")
        return 0
    db = _open_db(settings, check=False)
    try:
        before = current_revision(db)
        after = upgrade(db)
    finally:
        db.dispose()
    where = db.url.render_as_string(hide_password=True)
    if before == after:
        print(f"{where}: already at revision {after}")
    else:
        print(f"{where}: upgraded from {before or 'empty'} to revision {after}")
    return 0


@_reports_errors
def _db_current(args: argparse.Namespace) -> int:
    from server.db import current_revision, head_revision

    db = _open_db(Settings.from_args(args), check=False)
    try:
        current = current_revision(db)
    finally:
        db.dispose()
    head = head_revision()
    print(f"{current or 'empty'} (this fapl ships {head})")
    return 0 if current == head else 1


@_reports_errors
def _raters_add(args: argparse.Namespace) -> int:
    from server import auth
    from server.api.admin import invite_url

    settings = Settings.from_args(args)
    db = _open_db(settings)
    try:
        with db.write() as session:
            rater, token = auth.create_rater(session, args.name, args.role, via="cli")
            rid, name, role = rater.id, rater.name, rater.role
    finally:
        db.dispose()
    url = invite_url(settings.public_url, token)
    if args.json:
        print(
            json.dumps({"id": rid, "name": name, "role": role, "token": token, "invite_url": url})
        )
    else:
        print(f"created {role} {name!r} (id {rid})")
        print(f"token (shown only now, store it safely): {token}")
        if url:
            print(f"invite link: {url}")
    return 0


@_reports_errors
def _raters_list(args: argparse.Namespace) -> int:
    from server import auth

    db = _open_db(Settings.from_args(args))
    try:
        with db.read() as session:
            rows = [
                {
                    "id": r.id,
                    "name": r.name,
                    "role": r.role,
                    "disabled": r.disabled,
                    "created_at": r.created_at.isoformat(),
                }
                for r in auth.list_raters(session)
            ]
    finally:
        db.dispose()
    if args.json:
        print(json.dumps(rows))
        return 0
    print(f"{'id':>5}  {'name':<24} {'role':<9} {'status':<9} created")
    for r in rows:
        status = "disabled" if r["disabled"] else "active"
        print(f"{r['id']:>5}  {r['name']:<24} {r['role']:<9} {status:<9} {r['created_at']}")
    return 0


@_reports_errors
def _raters_disable(args: argparse.Namespace) -> int:
    from server import auth

    db = _open_db(Settings.from_args(args))
    try:
        with db.write() as session:
            rater = auth.disable_rater(session, args.rater, via="cli")
            rid, name = rater.id, rater.name
    finally:
        db.dispose()
    print(f"disabled {name!r} (id {rid}); their token no longer works")
    return 0


def _add_export_command(subparsers: argparse._SubParsersAction) -> None:
    from server.export.pseudonyms import PSEUDONYM_SALT_ENV
    from server.export.tables import FORMATS

    p = subparsers.add_parser(
        "export",
        help="export the preference dataset (JSONL or Parquet)",
        description="Write every judgement with both segments' arrays, a per-pair aggregate "
        "and metadata.json to a directory (schema: docs/export.md). Preference = P(A > B): "
        "1.0 = (1,0), 0.0 = (0,1), 0.5 = tie.",
    )
    p.add_argument("--format", choices=FORMATS, default="parquet", help="(default: parquet)")
    p.add_argument(
        "--out", required=True, metavar="DIR", help="directory to write; created, must be empty"
    )
    p.add_argument("--force", action="store_true", help="write into a non-empty --out directory")
    p.add_argument(
        "--pseudonym-salt",
        metavar="SECRET",
        default=None,
        help="deployment secret (>= 16 characters) that makes rater pseudonyms stable across "
        f"exports [env {PSEUDONYM_SALT_ENV}; default: a random salt per export]",
    )
    p.add_argument(
        "--batch-size", type=int, default=500, help="judgements read and written per batch"
    )
    Settings.add_arguments(p, ("db_url", "store_dir"))
    p.set_defaults(handler=_export_command)


def _export_command(args: argparse.Namespace) -> int:
    from server.db import Database, check_schema
    from server.errors import DomainError
    from server.export.dataset import export_dataset
    from server.export.pseudonyms import PSEUDONYM_SALT_ENV, salt_from_env
    from server.store.store import SegmentStore

    try:
        settings = Settings.from_args(args)
        if args.pseudonym_salt is not None:
            salt = salt_from_env({PSEUDONYM_SALT_ENV: args.pseudonym_salt})
        else:
            salt = salt_from_env()
        store = SegmentStore(settings.store_dir)
        db = Database(settings.db_url)
        try:
            check_schema(db)
            summary = export_dataset(
                db,
                store.read,
                args.out,
                args.format,
                salt=salt,
                overwrite=args.force,
                batch_size=args.batch_size,
            )
        finally:
            db.dispose()
    except (DomainError, ValueError, FileNotFoundError, ImportError) as exc:
        print(f"fapl: error: {exc}", file=sys.stderr)
        return 1
    print(
        f"exported {summary.n_judgements} judgements of {summary.n_pairs} pairs "
        f"(judgement ids <= {summary.as_of_judgement_id}) to {summary.out_dir}"
    )
    return 0
