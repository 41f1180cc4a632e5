"""`fapl` — the one command line of the project.

Each package that offers commands has a ``cli.py`` with ``register(subparsers)``; this module
only gathers them. Handlers import their heavy dependencies themselves, so ``fapl --help``
stays fast.
"""

from __future__ import annotations

import argparse
import logging
import sys

import envsim.cli
import fapl.jobs
import fapl.run
import server.cli
import trainer.baselines.cli
import trainer.cli
import trainer.experiment.cli
import trainer.preference.rate
import trainer.worker
import web.cli

# The modules whose register() adds subcommands, in the order --help lists them: plain
# imports, so that a renamed or broken module fails here loudly instead of silently losing
# its commands.
COMMAND_MODULES = (
    fapl.run,
    envsim.cli,
    trainer.cli,
    trainer.baselines.cli,
    trainer.experiment.cli,
    trainer.worker,
    fapl.jobs,
    trainer.preference.rate,
    server.cli,
    web.cli,
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fapl",
        description=(
            "Feedback-efficient active preference learning for socially aware robot "
            "navigation: crowd simulator, trainer and preference-labelling service."
        ),
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMAND_MODULES:
        module.register(subparsers)
    # `fapl eval --policy PATH`: envsim knows nothing of the trainer's checkpoints, so the
    # trainer's loader is handed to its command here (lazy: torch loads only when used).
    subparsers.choices["eval"].set_defaults(load_checkpoint=_load_checkpoint)
    return parser


def _load_checkpoint(path, cfg, seed):
    return trainer.baselines.cli.load_checkpoint_policy(path, cfg, seed)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # the command line as typed, for the records that name it (fapl experiment's report)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not args.verbose:
        # Alembic narrates every migration step at INFO, httpx every request the API client
        # sends (fapl rate: a line per rater it creates); the commands say what they did.
        for name in ("alembic", "httpx"):
            logging.getLogger(name).setLevel(logging.WARNING)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    try:
        return int(args.handler(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
