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
import json
import os
import shlex
import signal
import sys
from pathlib import Path
from typing import Any

__all__ = ["register"]

# option dest -> TrainConfig field (top level); SAC options are listed separately.
_TOP = (
    "algo",
    "reward",
    "preset",
    "humans",
    "episodes",
    "seed",
    "num_envs",
    "buffer_capacity",
    "batch_size",
    "learning_starts",
    "random_steps",
    "updates_per_step",
    "demos",
    "demos_from",
    "exploration_episodes",
    "temporary_episodes",
    "entropy_k",
    "entropy_reference",
    "labels",
    "labels_per_round",
    "round_every",
    "segment_length",
    "segment_pool",
    "selection",
    "oversample",
    "rater",
    "rater_beta",
    "rater_gamma",
    "rater_mistake",
    "rater_tie",
    "service_url",
    "service_run",
    "service_store",
    "raters_per_pair",
    "round_timeout",
    "round_min_labels",
    "poll_every",
    "reward_members",
    "reward_hidden",
    "reward_epochs",
    "heldout_segments",
    "eval_every",
    "eval_episodes",
    "eval_first_case",
    "out",
    "first_eval_at",
    "checkpoint_every",
    "checkpoint_minutes",
    "log_every",
    "torch_threads",
)
_SAC = ("gamma", "tau", "encoder", "init_alpha", "hidden_sizes")
_DISPLAY = ("tensorboard", "progress", "progress_every")

_EPILOG = """\
stopping and resuming:
  Ctrl-C (SIGINT) or SIGTERM lets the current step finish, writes a checkpoint into
  DIR/checkpoint/ and exits with code 130 (SIGINT) / 143 (SIGTERM), printing the command
  that continues the run; a second Ctrl-C stops at once without one. Checkpoints are also
  written every --checkpoint-minutes (5) and every --checkpoint-every episodes (1000), and
  at the end. `fapl train --resume DIR` continues from the checkpoint and gives the same
  result, bit for bit, as a run that never stopped; with it only --episodes (to extend
  the run), --checkpoint-minutes, --checkpoint-every, --progress-every, --no-progress,
  --no-tensorboard and, for --rater service, where the service is (--service-url,
  --service-store) and --poll-every may be given.

progress:
  on a terminal a bar on stderr; otherwise (a log file, a job runner) a summary line every
  --progress-every seconds (30). Either way a line announces each phase: demonstrations,
  warm-up (random actions), training, every evaluation and its result, checkpoints. The
  first evaluation comes after --first-eval-at episodes (100), then every --eval-every.
"""


def _sizes(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(t) for t in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated ints like 256,256, got {text!r}"
        ) from None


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
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    g = p.add_argument_group("run")
    g.add_argument(
        "--algo",
        help="sac (SAC on --reward) | fapl (Algorithm 3: demonstrations and curious exploration, "
        "then preference rounds) | apl (preference rounds from a random policy) (sac)",
    )
    g.add_argument(
        "--reward",
        help="handcrafted (Eq. 1) | entropy (k-NN state entropy) with sac; learnt with fapl / "
        "apl (handcrafted; fapl / apl: learnt)",
    )
    g.add_argument("--preset", help="scenario preset: fapl | crowdnav (fapl)")
    g.add_argument("--humans", type=int, help="humans per episode (5)")
    g.add_argument(
        "--episodes", type=int, help="training episodes (10000; entropy: --exploration-episodes)"
    )
    g.add_argument("--seed", type=int, help="seed of everything random (0)")
    g.add_argument("--out", help="run directory (runs/train)")
    g.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its checkpoint")
    g.add_argument("--num-envs", dest="num_envs", type=int, help="worlds stepped together (8)")
    g.add_argument("--torch-threads", dest="torch_threads", type=int, help="torch threads (1)")
    g = p.add_argument_group("replay and updates")
    g.add_argument("--buffer-capacity", dest="buffer_capacity", type=int, help="EB rows (1e6)")
    g.add_argument("--batch-size", dest="batch_size", type=int, help="minibatch size (256)")
    g.add_argument(
        "--learning-starts",
        dest="learning_starts",
        type=int,
        help="transitions before the first update (5000)",
    )
    g.add_argument(
        "--random-steps",
        dest="random_steps",
        type=int,
        help="transitions with random actions (default: --learning-starts)",
    )
    g.add_argument(
        "--updates-per-step",
        dest="updates_per_step",
        type=float,
        help="SAC updates per collected transition (1.0)",
    )
    g = p.add_argument_group("hybrid experience (Algorithm 1)")
    g.add_argument("--demos", type=int, help="scripted-expert demonstration episodes (0)")
    g.add_argument(
        "--demos-from",
        dest="demos_from",
        metavar="DIR",
        help="recorded demonstrations: segment store dir or JSONL file/dir",
    )
    g.add_argument(
        "--exploration-episodes",
        dest="exploration_episodes",
        type=int,
        help="curious exploration length (3000)",
    )
    g.add_argument(
        "--temporary-episodes",
        dest="temporary_episodes",
        type=int,
        help="first episodes stored in B (1000)",
    )
    g.add_argument("--entropy-k", dest="entropy_k", type=int, help="k of the k-NN entropy (5)")
    g.add_argument(
        "--entropy-reference",
        dest="entropy_reference",
        type=int,
        help="reference states per k-NN search (16384)",
    )
    g = p.add_argument_group("preference learning (--algo fapl | apl; Algorithms 2-3)")
    g.add_argument("--labels", type=int, help="total queries M over the run (1500)")
    g.add_argument(
        "--labels-per-round", dest="labels_per_round", type=int, help="queries per round (50)"
    )
    g.add_argument(
        "--round-every",
        dest="round_every",
        type=int,
        help="transitions between preference rounds (5000)",
    )
    g.add_argument(
        "--segment-length", dest="segment_length", type=int, help="steps per segment (35)"
    )
    g.add_argument(
        "--segment-pool",
        dest="segment_pool",
        type=int,
        help="recent segments kept as query candidates (1000)",
    )
    g.add_argument(
        "--selection", help="query selection: disagreement | uniform | entropy (disagreement)"
    )
    g.add_argument("--oversample", type=int, help="candidate pairs drawn per query kept (10)")
    g.add_argument(
        "--rater",
        help="judgement source: synthetic | service, the labelling service's raters with "
        "the operator token in FAPL_TOKEN (synthetic)",
    )
    g.add_argument("--service-url", dest="service_url", help="--rater service: the service's URL")
    g.add_argument(
        "--service-run",
        dest="service_run",
        type=int,
        help="--rater service: the run (job id) its pairs and judgements belong to",
    )
    g.add_argument(
        "--service-store",
        dest="service_store",
        help="--rater service: the segment store directory the service replays from",
    )
    g.add_argument(
        "--raters-per-pair",
        dest="raters_per_pair",
        type=int,
        help="--rater service: judgements each pair needs, averaged (1)",
    )
    g.add_argument(
        "--round-timeout",
        dest="round_timeout",
        type=float,
        help="--rater service: seconds before a round closes with the pairs answered (600)",
    )
    g.add_argument(
        "--round-min-labels",
        dest="round_min_labels",
        type=int,
        help="--rater service: answered pairs a timed-out round needs to close (1)",
    )
    g.add_argument(
        "--poll-every",
        dest="poll_every",
        type=float,
        help="--rater service: seconds between polls for judgements (2)",
    )
    g.add_argument(
        "--rater-beta", dest="rater_beta", type=float, help="rater rationality, inf: exact (inf)"
    )
    g.add_argument(
        "--rater-gamma", dest="rater_gamma", type=float, help="rater myopic discount (1.0)"
    )
    g.add_argument(
        "--rater-mistake", dest="rater_mistake", type=float, help="rater mistake rate (0.0)"
    )
    g.add_argument("--rater-tie", dest="rater_tie", type=float, help="rater tie threshold (0.0)")
    g.add_argument(
        "--reward-members", dest="reward_members", type=int, help="reward ensemble size (3)"
    )
    g.add_argument(
        "--reward-hidden", dest="reward_hidden", type=int, help="reward model width (256)"
    )
    g.add_argument(
        "--reward-epochs", dest="reward_epochs", type=int, help="most epochs per refit (50)"
    )
    g.add_argument(
        "--heldout-segments",
        dest="heldout_segments",
        type=int,
        help="held-out segments per scripted behaviour for the Spearman, 0: none (20)",
    )
    g = p.add_argument_group("SAC")
    g.add_argument("--gamma", type=float, help="discount (0.99)")
    g.add_argument("--tau", type=float, help="Polyak coefficient (0.02)")
    g.add_argument("--lr", type=float, help="learning rate of actor, critics and alpha (2e-4)")
    g.add_argument("--init-alpha", dest="init_alpha", type=float, help="initial temperature (1e-3)")
    g.add_argument("--encoder", help="attention | flat (attention)")
    g.add_argument(
        "--hidden-sizes",
        dest="hidden_sizes",
        type=_sizes,
        help="hidden layer widths, e.g. 256,256 (256,256)",
    )
    g = p.add_argument_group("evaluation and output")
    g.add_argument(
        "--eval-every", dest="eval_every", type=int, help="episodes between evaluations (500)"
    )
    g.add_argument(
        "--first-eval-at",
        dest="first_eval_at",
        type=int,
        help="also evaluate once this many episodes finished, 0: not (100)",
    )
    g.add_argument(
        "--eval-episodes", dest="eval_episodes", type=int, help="test cases per evaluation (100)"
    )
    g.add_argument(
        "--eval-first-case", dest="eval_first_case", type=int, help="first test case (0)"
    )
    g.add_argument(
        "--checkpoint-every",
        dest="checkpoint_every",
        type=int,
        help="episodes between checkpoints, 0: not by episodes (1000)",
    )
    g.add_argument(
        "--checkpoint-minutes",
        dest="checkpoint_minutes",
        type=float,
        help="minutes between checkpoints, 0: not by time (5)",
    )
    g.add_argument(
        "--log-every", dest="log_every", type=int, help="updates between loss logs (1000)"
    )
    g.add_argument(
        "--no-tensorboard",
        dest="tensorboard",
        action="store_false",
        default=None,
        help="do not write TensorBoard events",
    )
    g.add_argument(
        "--no-progress",
        dest="progress",
        action="store_false",
        default=None,
        help="no progress output (bar, summary and phase lines)",
    )
    g.add_argument(
        "--progress-every",
        dest="progress_every",
        type=float,
        metavar="SECONDS",
        help="seconds between summary lines when stderr is not a terminal (30)",
    )
    p.set_defaults(handler=_handle)


def _error(message: str) -> int:
    print(f"fapl train: error: {message}", file=sys.stderr)
    return 2


def _given(args: argparse.Namespace, names: tuple[str, ...]) -> dict[str, Any]:
    return {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}


def build_config(args: argparse.Namespace) -> tuple[Any, bool]:
    """(TrainConfig, resume?) from parsed options; raises ValueError naming the field."""
    from trainer.config import RESUMABLE_FIELDS, TrainConfig
    from trainer.sac import SACConfig

    top = _given(args, _TOP)
    sac = _given(args, _SAC)
    if args.lr is not None:
        sac.update(actor_lr=args.lr, critic_lr=args.lr, alpha_lr=args.lr)
    display = _given(args, _DISPLAY)
    if args.resume is not None:
        path = Path(args.resume) / "config.json"
        if not path.is_file():
            raise ValueError(f"--resume: {str(args.resume)!r} holds no run (no config.json)")
        saved = TrainConfig.from_saved(json.loads(path.read_text()))
        changed = sorted(k for k in [*top, *sac] if k not in RESUMABLE_FIELDS)
        if changed:
            allowed = ", ".join(_option(f) for f in sorted(RESUMABLE_FIELDS - {"out"}))
            raise ValueError(
                f"TrainConfig.{changed[0]} cannot change when resuming (only {allowed} can); "
                f"drop {', '.join(_option(c) for c in changed)}"
            )
        return saved.replace(out=str(args.resume), **top, **display), True
    cfg = (
        TrainConfig(**top, **display, sac=SACConfig(**sac))
        if sac
        else TrainConfig(**top, **display)
    )
    if cfg.demos_from is not None and not Path(cfg.demos_from).exists():
        raise ValueError(f"TrainConfig.demos_from: {cfg.demos_from!r} does not exist")
    return cfg, False


def _option(name: str) -> str:
    return {"progress": "--no-progress", "tensorboard": "--no-tensorboard"}.get(
        name, "--" + name.replace("_", "-")
    )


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
