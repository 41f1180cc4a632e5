"""``fapl baseline``: train CADRL, SARL, RGL or RGL's model-predictive variant; and the checkpoint loader of ``fapl eval``.

Heavy imports (torch) happen in the handlers, so ``fapl --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from envsim.cli import add_preset_argument

__all__ = ["register", "load_checkpoint_policy"]

_FIELDS = (
    ("humans", int, "humans in the training episodes (5)"),
    ("seed", int, "seed of everything (0)"),
    ("il_episodes", int, "ORCA demonstration episodes (3000, CrowdNav's)"),
    ("il_epochs", int, "imitation passes over the memory (50)"),
    ("rl_episodes", int, "RL episodes (10000, CrowdNav's)"),
    ("train_batches", int, "SGD batches after each RL episode (100)"),
    ("epsilon_decay", int, "episodes over which epsilon goes 0.5 -> 0.1 (4000)"),
    ("target_update_interval", int, "episodes between target-network copies (50)"),
    ("num_envs", int, "worlds sampled side by side (4)"),
    ("gamma", float, "discount per second at v_pref (0.9)"),
    ("planning_depth", int, "rgl-mp: tree-search depth d (2, the RGL paper's best)"),
    ("planning_width", int, "rgl-mp: tree-search width w (2, the RGL paper's best)"),
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "baseline",
        help="train a CADRL, SARL, RGL or RGL-MP baseline (CrowdNav's IL + RL) into DIR/<model>.pt",
        description=(
            "Imitation learning on ORCA demonstrations, then epsilon-greedy RL with a "
            "target network and replay, over CrowdNav's 81 holonomic actions with the "
            "paper's reward and 90 deg field of view (trainer.baselines.train). rgl-mp: "
            "RGL's model-predictive variant, a learned state predictor and a d-step, "
            "w-wide tree search (trainer.baselines.planning). Evaluate the result with: "
            "fapl eval --policy DIR/<model>.pt"
        ),
    )
    p.add_argument("model", choices=("cadrl", "sarl", "rgl", "rgl-mp"))
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    add_preset_argument(p)
    for name, typ, text in _FIELDS:
        p.add_argument("--" + name.replace("_", "-"), dest=name, type=typ, help=text)
    p.add_argument(
        "--query-env",
        dest="query_env",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="--query-env: look ahead by reading every human's true next state from the "
        "simulator, those outside the field of view too (CrowdNav's query_env; privileged "
        "under partial observation); --no-query-env: the robot's own constant-velocity "
        "prediction of the humans it tracks (default: --no-query-env with --preset fapl, "
        "--query-env with --preset crowdnav; rgl-mp: its own predictor only)",
    )
    p.add_argument("--torch-threads", type=int, default=1, help="torch threads (1)")
    p.set_defaults(handler=_train)


def _train(args: argparse.Namespace) -> int:
    import torch

    from trainer.baselines.train import BaselineConfig, train_baseline

    torch.set_num_threads(max(1, args.torch_threads))
    kw: dict[str, Any] = {
        n: getattr(args, n) for n, _, _ in _FIELDS if getattr(args, n) is not None
    }
    try:
        cfg = BaselineConfig(model=args.model, preset=args.preset, query_env=args.query_env, **kw)
    except ValueError as exc:
        print(f"fapl: error: {exc}", file=sys.stderr)
        return 2
    seen: list[str] = []

    def log(episode: int, outcome: str) -> None:
        seen.append(outcome)
        if episode % 100 == 0:
            last = seen[-100:]
            rate = sum(o == "success" for o in last) / len(last)
            print(
                f"RL episode {episode}: success {rate:.2f} over the last {len(last)}",
                file=sys.stderr,
            )

    _, summary = train_baseline(cfg, args.out, log=log)
    outcomes = summary["rl_outcomes"]
    (args.out / f"{args.model}-summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    tail = outcomes[-100:]
    rate = sum(o == "success" for o in tail) / len(tail) if tail else float("nan")
    print(
        f"{args.model}: {summary.get('il_samples', 0)} IL samples, {len(outcomes)} RL episodes "
        f"(success {rate:.2f} over the last {len(tail)}), {summary['wall_time_s']:.0f} s "
        f"-> {args.out / (args.model + '.pt')}"
    )
    return 0


def load_checkpoint_policy(path: Path, cfg: Any, seed: int = 0) -> Any:
    """An evaluation policy from a checkpoint file or run directory: a baseline
    (``fapl baseline``'s ``<model>.pt``) or a SAC agent (``best_agent.pt``, or a training
    run directory's checkpointed agent). Raises ValueError if it is neither."""
    import torch

    from trainer.baselines.agent import CHECKPOINT_KIND, load

    p = Path(path)
    if p.is_file():
        try:
            saved = torch.load(p, map_location="cpu", weights_only=False)
        except Exception as exc:  # not a torch file at all
            raise ValueError(
                f"{path} is not a saved policy ({type(exc).__name__}: {exc})"
            ) from None
        if isinstance(saved, dict) and saved.get("kind") == CHECKPOINT_KIND:
            return load(p, cfg, seed)
    from trainer.train import SACEvalPolicy, load_agent

    try:
        agent = load_agent(p)
    except (FileNotFoundError, KeyError, TypeError) as exc:
        raise ValueError(f"{path} is neither a baseline nor a SAC checkpoint ({exc})") from None
    if agent.spec.num_humans != cfg.humans:
        raise ValueError(
            f"the SAC agent in {path} was trained with {agent.spec.num_humans} humans, "
            f"not {cfg.humans} (--humans)"
        )
    return SACEvalPolicy(agent)
