"""``fapl eval`` and ``fapl demo``: the simulator's commands (heavy imports in the handlers)."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from pathlib import Path

__all__ = ["register", "preset_name", "add_preset_argument"]

# the registry lives in envsim.evaluate (imported lazily); these are its built-in names,
# for --help only: any registered policy name is accepted
_BUILTIN_POLICIES = ("orca", "orca-full", "straight", "random")


def _nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {v}")
    return v


def _pos_int(text: str) -> int:
    v = _nonneg_int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {v}")
    return v


def preset_name(text: str) -> str:
    """argparse ``type`` of ``--preset``: a name in :data:`envsim.scenarios.PRESETS`.

    The one list of presets is imported here, when the option is parsed, so building the
    command line stays light (envsim.scenarios loads numba).
    """
    from envsim.scenarios import PRESETS

    if text not in PRESETS:
        raise argparse.ArgumentTypeError(
            f"unknown preset {text!r}; expected one of {', '.join(PRESETS)}"
        )
    return text


class _DeprecatedAlias(argparse.Action):
    """An old option name that still works, with a warning naming the new one."""

    def __init__(self, option_strings, dest, new: str, **kwargs) -> None:
        super().__init__(option_strings, dest, **kwargs)
        self.new = new

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(f"fapl: warning: {option_string} is deprecated; use {self.new}", file=sys.stderr)
        setattr(namespace, self.dest, values)


def add_preset_argument(parser: argparse.ArgumentParser, default: str = "fapl") -> None:
    """``--preset NAME`` (:func:`preset_name`), with ``--scenario`` as a hidden deprecated
    alias (``fapl eval`` and ``fapl demo`` called it that)."""
    parser.add_argument(
        "--preset",
        type=preset_name,
        default=default,
        help=f"scenario preset: fapl (the paper's arena) or crowdnav (CrowdNav's circle "
        f"crossing); default {default}",
    )
    parser.add_argument(
        "--scenario",
        dest="preset",
        type=preset_name,
        action=_DeprecatedAlias,
        new="--preset",
        default=argparse.SUPPRESS,
        help=argparse.SUPPRESS,
    )


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``eval`` and ``demo`` to the ``fapl`` command line."""
    p = subparsers.add_parser(
        "eval",
        help="run a robot policy over a preset's test cases and write its metrics as JSON",
        description=(
            "Run a robot policy over test cases FIRST_CASE.. of a preset (crowdnav: "
            "CrowdNav's test case k, seed 1000+k; fapl: default_rng([2022, k]), never a "
            "training seed) and write the metrics (success/collision/time-out rates, mean "
            "time to goal over successes, discomfort frequency, minimum separation, path "
            "length, jerk; see envsim.metrics) plus one record per episode as JSON."
        ),
    )
    add_preset_argument(p)
    p.add_argument(
        "--policy",
        default="orca",
        help=f"robot policy: {', '.join(_BUILTIN_POLICIES)}, a registered one, or the path of "
        "a saved policy (a trained baseline or SAC agent; default orca: CrowdNav's ORCA robot)",
    )
    p.add_argument("--humans", type=_nonneg_int, default=5, help="number of humans (default 5)")
    p.add_argument("--episodes", type=_pos_int, default=500, help="test cases to run (default 500)")
    p.add_argument(
        "--first-case", type=_nonneg_int, default=0, help="index of the first test case (default 0)"
    )
    p.add_argument(
        "--seed",
        type=_nonneg_int,
        default=0,
        help="seed of the policy's own randomness (the cases are fixed; default 0)",
    )
    p.add_argument(
        "--num-envs",
        type=_pos_int,
        default=64,
        help="worlds stepped together in the vector env (default 64)",
    )
    p.add_argument(
        "--json",
        type=Path,
        required=True,
        metavar="PATH",
        help="where to write the JSON report ('-' for stdout)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(handler=_eval)

    d = subparsers.add_parser(
        "demo",
        help="simulate one short episode and write its animation (GIF) and last frame (PNG)",
        description="Run one episode with a scripted robot and draw it like the paper's Fig. 3.",
    )
    d.add_argument("--out", type=Path, required=True, metavar="DIR", help="output directory")
    add_preset_argument(d)
    d.add_argument("--humans", type=_nonneg_int, default=10, help="number of humans (default 10)")
    d.add_argument("--seed", type=_nonneg_int, default=0, help="episode seed (default 0)")
    d.add_argument(
        "--steps",
        type=_pos_int,
        default=None,
        help="stop after this many steps (default: when the episode ends)",
    )
    d.add_argument(
        "--policy",
        choices=("orca", "orca-full", "straight"),
        default="orca",
        help="robot policy (default orca)",
    )
    d.add_argument("--fps", type=float, default=8.0, help="animation frames per second (default 8)")
    d.set_defaults(handler=_demo)


def _fail(message: str) -> int:
    print(f"fapl: error: {message}", file=sys.stderr)
    return 2


def _write_json(path: Path, payload: dict) -> None:
    text = json.dumps(payload, indent=1, allow_nan=False) + "\n"
    if str(path) == "-":
        sys.stdout.write(text)
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(text)
    os.replace(tmp, path)  # never a half-written report


def _eval(args: argparse.Namespace) -> int:
    from envsim.evaluate import evaluate
    from envsim.scenarios import make_config

    policy = args.policy
    # A path is a saved policy. envsim cannot read the trainer's checkpoints: the command
    # line that gathers the packages hands the loader in as ``args.load_checkpoint``
    # (``loader(path, config, seed) -> EvalPolicy``).
    loader = getattr(args, "load_checkpoint", None)
    if loader is not None and Path(policy).exists():
        try:
            policy = loader(Path(policy), make_config(args.preset, humans=args.humans), args.seed)
        except ValueError as exc:
            return _fail(str(exc))
    try:
        report = evaluate(
            args.preset,
            policy,
            args.humans,
            args.episodes,
            first_case=args.first_case,
            seed=args.seed,
            num_envs=args.num_envs,
            progress=not args.no_progress and sys.stderr.isatty(),
        )
    except ValueError as exc:
        return _fail(str(exc))
    payload = report.to_json()
    _write_json(args.json, payload)
    m = payload["metrics"]
    ci = payload["intervals"]

    def band(key: str, fmt: str = ".3f") -> str:
        iv = ci[key]
        return "" if iv is None else f" [{iv[0]:{fmt}}, {iv[1]:{fmt}}]"

    t = m["mean_success_time"]
    line = (
        f"{args.preset} {args.policy} N={args.humans}, {m['episodes']} episodes "
        f"(95% bootstrap intervals): "
        f"success {m['success_rate']:.3f}{band('success_rate')}, "
        f"collision {m['collision_rate']:.3f}{band('collision_rate')}, "
        f"time-out {m['timeout_rate']:.3f}{band('timeout_rate')}, "
        f"time {'n/a' if t is None else f'{t:.2f} s'}{band('mean_success_time', '.2f')}, "
        f"discomfort {m['discomfort_frequency']:.3f}{band('discomfort_frequency')}"
    )
    where = "" if str(args.json) == "-" else f" -> {args.json}"
    print(line + where, file=sys.stderr if str(args.json) == "-" else sys.stdout)
    return 0


def _demo(args: argparse.Namespace) -> int:
    import numpy as np
    from PIL import Image

    from envsim.env import CrowdEnv
    from envsim.evaluate import make_policy
    from envsim.render import save_frames

    if not (math.isfinite(args.fps) and args.fps > 0):
        return _fail(f"--fps must be a positive number, got {args.fps}")
    try:
        env = CrowdEnv(preset=args.preset, humans=args.humans, render_mode="rgb_array")
        policy = make_policy(args.policy, env.config, args.seed)
    except ValueError as exc:
        return _fail(str(exc))
    obs, info = env.reset(seed=args.seed)
    policy.start(0, 0)
    frames = [env.render()]
    steps = 0
    while args.steps is None or steps < args.steps:
        state = env.full_state()
        batch_obs = {k: v[None] for k, v in obs.items()}
        action = np.asarray(policy(batch_obs, state.as_batch()))[0]
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        frames.append(env.render())
        if terminated or truncated:
            break
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    gif = save_frames(frames, out / "episode.gif", fps=args.fps)
    png = out / "last_frame.png"
    Image.fromarray(frames[-1]).save(png)
    outcome = info["outcome"] or f"stopped after {steps} steps"
    print(
        f"{args.preset} demo, {args.humans} humans, seed {args.seed}, policy {args.policy}: "
        f"{outcome} at t = {info['time']:.2f} s"
    )
    print(f"animation: {gif}")
    print(f"last frame: {png}")
    return 0
