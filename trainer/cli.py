"""``fapl train``: train SAC with the handcrafted (Eq. 1), the state-entropy or a learnt reward.

Examples::

    fapl train --algo fapl --labels 1500 --rater synthetic --demos 500 --out runs/fapl
    fapl train --algo apl --labels 1500 --rater synthetic --out runs/apl

    fapl train --algo sac --reward handcrafted --episodes 2000 --humans 5 --seed 0 \\
        --demos 500 --out runs/sac-h5
    fapl train --reward entropy --episodes 3000 --demos 500 --out runs/explore
    fapl train --resume runs/sac-h5 --episodes 4000      # continue (and extend) a run
    fapl train --demos-from runs/store --out runs/from-teleop   # recorded demonstrations

Every option maps to a field of :class:`trainer.config.TrainConfig` (unset options keep
its defaults). A bad value fails before anything runs, with exit code 2 and a message on
stderr naming the field. Heavy imports (torch, the simulator) happen in the handler only.

Ctrl-C (SIGINT) or SIGTERM: a checkpoint at the end of the current step, then exit code
130 / 143 and the ``--resume`` command on stderr (:data:`_EPILOG`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import signal
import sys
from dataclasses import Field, fields
from pathlib import Path
from typing import Any

from trainer.flags import (
    GROUPS,
    RUN,
    default_of,
    default_text,
    flag_of,
    option,
    parse_type,
    show,
)

__all__ = ["register", "add_config_options", "given_options"]


def _epilog() -> str:
    """The epilog of ``fapl train --help``, its defaults read from :class:`TrainConfig`."""
    from trainer.config import TrainConfig

    d = {f.name: show(default_of(f)) for f in fields(TrainConfig) if flag_of(f) is not None}
    return f"""\
stopping and resuming:
  Ctrl-C (SIGINT) or SIGTERM lets the current step finish, writes a checkpoint into
  DIR/checkpoint/ and exits with code 130 (SIGINT) / 143 (SIGTERM), printing the command
  that continues the run; a second Ctrl-C stops at once without one. Checkpoints are also
  written every --checkpoint-minutes ({d["checkpoint_minutes"]}) and every --checkpoint-every episodes
  ({d["checkpoint_every"]}), and at the end. `fapl train --resume DIR` continues from the checkpoint and
  gives the same result, bit for bit, as a run that never stopped; with it only --episodes
  (to extend the run), --checkpoint-minutes, --checkpoint-every, --progress-every,
  --no-progress, --no-tensorboard and, for --rater service, where the service is
  (--service-url, --service-store) and --poll-every may be given.

progress:
  on a terminal a bar on stderr; otherwise (a log file, a job runner) a summary line every
  --progress-every seconds ({d["progress_every"]}). Either way a line announces each phase:
  demonstrations, warm-up (random actions), training, every evaluation and its result,
  checkpoints. The first evaluation comes after --first-eval-at episodes ({d["first_eval_at"]}), then
  every --eval-every.
"""


def _flag_fields() -> list[tuple[Field, Any]]:
    """(field, default) of every option from a config field: TrainConfig's, then the
    SACConfig ones with TrainConfig's ``sac`` default (which differs from SACConfig's)."""
    from trainer.config import TrainConfig
    from trainer.sac_config import SACConfig

    top = [(f, default_of(f)) for f in fields(TrainConfig) if flag_of(f) is not None]
    sac = next(default_of(f) for f in fields(TrainConfig) if f.name == "sac")
    nested = [(f, getattr(sac, f.name)) for f in fields(SACConfig) if flag_of(f) is not None]
    return top + nested


def add_config_options(
    p: argparse.ArgumentParser, skip: frozenset[str] = frozenset()
) -> dict[str, argparse._ArgumentGroup]:
    """An option for every config field that is a flag (but the fields in ``skip``), in
    :data:`~trainer.flags.GROUPS`, each help with its default; returns the groups. Unset
    options are None (:func:`given_options` reads the set ones)."""
    groups = {title: p.add_argument_group(title) for title in GROUPS}
    dests: set[str] = set()
    for f, default in _flag_fields():
        fl = flag_of(f)
        assert fl is not None and f.name not in dests, f.name  # one option per field
        if f.name in skip:
            continue
        dests.add(f.name)
        text = default_text(f, default)
        help = fl.help if text is None else f"{fl.help} ({text})"
        if isinstance(default, bool):  # --no-X turns off what is on by default
            action = "store_false" if default else "store_true"
            groups[fl.group].add_argument(
                option(f), dest=f.name, action=action, default=None, help=help
            )
        else:
            groups[fl.group].add_argument(
                option(f), dest=f.name, type=parse_type(f), metavar=fl.metavar, help=help
            )
    return groups


def given_options(args: argparse.Namespace) -> tuple[dict[str, Any], dict[str, Any]]:
    """The config fields the options given set: (TrainConfig's, the SACConfig ones)."""
    from trainer.config import TrainConfig

    top_fields = {f.name for f in fields(TrainConfig)}
    top: dict[str, Any] = {}
    sac: dict[str, Any] = {}
    for f, _ in _flag_fields():
        value = getattr(args, f.name, None)
        fl = flag_of(f)
        if value is None or fl is None:
            continue
        given = top if f.name in top_fields else sac
        given.update(dict.fromkeys((f.name, *fl.sets), value))
    return top, sac


def register(subparsers: Any) -> None:
    """Add ``train`` to the ``fapl`` command line."""
    p = subparsers.add_parser(
        "train",
        help="train SAC on the handcrafted, the state-entropy or a learnt reward (FAPL, APL)",
        description=(
            "Train SAC with the handcrafted (Eq. 1) or the state-entropy reward, or run FAPL / "
            "APL (a reward learnt from preferences of a synthetic rater). Unset options "
            "keep TrainConfig's defaults (in parentheses); see docs/trainer.md."
        ),
        epilog=_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    groups = add_config_options(p)
    groups[RUN].add_argument(
        "--resume", metavar="DIR", help="continue the run in DIR from its checkpoint"
    )
    p.set_defaults(handler=_handle)


def _error(message: str) -> int:
    print(f"fapl train: error: {message}", file=sys.stderr)
    return 2


def build_config(args: argparse.Namespace) -> tuple[Any, bool]:
    """(TrainConfig, resume?) from parsed options; raises ValueError naming the field.

    Only the options given are set; the others keep TrainConfig's defaults (with
    ``--resume``: the run's saved values)."""
    from trainer.config import RESUMABLE_FIELDS, TrainConfig

    top, sac = given_options(args)
    if args.resume is not None:
        path = Path(args.resume) / "config.json"
        if not path.is_file():
            raise ValueError(f"--resume: {str(args.resume)!r} holds no run (no config.json)")
        saved = TrainConfig.from_saved(json.loads(path.read_text()))
        changed = sorted(k for k in [*top, *sac] if k not in RESUMABLE_FIELDS)
        if changed:
            allowed = ", ".join(_option(f) for f in sorted(RESUMABLE_FIELDS - {"out"}))
            drop = ", ".join(sorted({_option(c) for c in changed}))
            raise ValueError(
                f"TrainConfig.{changed[0]} cannot change when resuming (only {allowed} can); "
                f"drop {drop}"
            )
        return saved.replace(out=str(args.resume), **top), True
    if sac:  # over TrainConfig's sac default, the one --help shows (not SACConfig's own)
        default = next(default_of(f) for f in fields(TrainConfig) if f.name == "sac")
        top["sac"] = dataclasses.replace(default, **sac)
    cfg = TrainConfig(**top)
    if cfg.demos_from is not None and not Path(cfg.demos_from).exists():
        raise ValueError(f"TrainConfig.demos_from: {cfg.demos_from!r} does not exist")
    return cfg, False


def _option(name: str) -> str:
    """The option that sets config field ``name`` (``--lr`` for the three learning rates)."""
    for f, _ in _flag_fields():
        fl = flag_of(f)
        if fl is not None and name in (f.name, *fl.sets):
            return option(f)
    raise ValueError(f"no option sets {name!r}")


def _resume_command(out: str) -> str:
    # The program as the user typed it when that was fapl (e.g. .venv/bin/fapl), so the
    # printed command runs as pasted; "fapl" otherwise (python -m fapl, tests).
    prog = sys.argv[0] if sys.argv and os.path.basename(sys.argv[0]) == "fapl" else "fapl"
    return f"{shlex.quote(prog)} train --resume {shlex.quote(out)}"


def _stopped(cfg: Any, signum: int, wrote: bool) -> int:
    """Say where the run stopped and how to continue it; the exit code 128 + signum."""
    from trainer.checkpoint import has_checkpoint, read_meta

    name = signal.Signals(signum).name
    if not has_checkpoint(cfg.out):
        print(
            f"fapl train: stopped by {name} before any checkpoint was written; nothing to resume",
            file=sys.stderr,
        )
        return 128 + signum
    counters = read_meta(cfg.out)["counters"]
    at = f"episode {counters['episodes']}/{cfg.episodes} (transition {counters['global_step']})"
    where = os.path.join(cfg.out, "checkpoint")
    if wrote:
        said = f"stopped by {name} at {at}; checkpoint in {where}"
    else:
        said = f"stopped by {name} without a new checkpoint; the latest, at {at}, is in {where}"
    print(f"fapl train: {said}\ncontinue with: {_resume_command(cfg.out)}", file=sys.stderr)
    return 128 + signum


def _handle(args: argparse.Namespace) -> int:
    try:
        cfg, resume = build_config(args)
    except ValueError as exc:
        return _error(str(exc))
    from trainer.checkpoint import has_checkpoint

    if not resume and has_checkpoint(cfg.out):
        return _error(
            f"TrainConfig.out: {cfg.out!r} already holds a run; use --resume {cfg.out} or another --out"
        )
    if resume and not has_checkpoint(cfg.out):
        return _error(f"--resume: no checkpoint in {cfg.out!r}")
    from trainer.train import TrainingInterrupted, train

    try:
        result = train(cfg, resume=resume)
    except TrainingInterrupted as exc:
        return _stopped(cfg, exc.signum, exc.checkpoint is not None)
    except KeyboardInterrupt:  # before train() took over the signals
        return _stopped(cfg, signal.SIGINT, False)
    ev = result.final_eval
    line = f"trained {result.episodes} episodes, {result.global_step} steps, {result.num_updates} updates -> {result.out}"
    if ev is not None:
        line += (
            f"; eval success {ev['success_rate']:.3f} collision {ev['collision_rate']:.3f} "
            f"timeout {ev['timeout_rate']:.3f} discomfort {ev['discomfort_frequency']:.4f}"
        )
    if result.best_eval is not None:
        line += f"; best eval success {result.best_eval['success_rate']:.3f} (best_agent.pt)"
    print(line)
    return 0
