"""``fapl web``: the web UI (viser) alone, against a running labelling service."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "web",
        help="run the web UI (labelling, tele-op, operator and admin views) against an API",
        description="Serve the browser UI for raters, operators and admins. It is a client of "
        "the labelling service's HTTP API only: each person signs in with their own token "
        "(an invite link http://HOST:PORT/#token=...). docs/web.md has the details.",
    )
    p.add_argument(
        "--api",
        required=True,
        metavar="URL",
        help="the labelling service, e.g. http://127.0.0.1:8000",
    )
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1)")
    p.add_argument("--port", type=int, default=8001, help="TCP port of the UI, 0 = any free (8001)")
    p.add_argument(
        "--public-url",
        default=None,
        metavar="URL",
        help="the UI's address as raters open it, for invite links (default: http://HOST:PORT)",
    )
    p.add_argument("--tick-hz", type=float, default=20.0, help="replay frames per second (20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the tele-op scenarios (0)")
    p.set_defaults(handler=_web)


def _web(args: argparse.Namespace) -> int:
    import sys
    import threading

    from web.app import WebApp

    if not 0 < args.tick_hz <= 120:
        print(f"fapl web: --tick-hz {args.tick_hz}: expected a rate in (0, 120]", file=sys.stderr)
        return 2
    try:
        app = WebApp(
            args.api,
            host=args.host,
            port=args.port,
            tick_hz=args.tick_hz,
            seed=args.seed,
            public_url=args.public_url,
        )
    except OSError as exc:
        print(f"fapl web: {exc}", file=sys.stderr)
        return 1
    health = app.health()["api"]
    print(
        f"fapl web: serving {app.url} for the API at {args.api} (API: {health.get('status')})",
        flush=True,
    )
    print(f"  raters open {app.public_url}/#token=<their token>", flush=True)
    try:
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        app.stop()
    return 0
