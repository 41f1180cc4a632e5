"""Benchmark: feedback efficiency (issue 10): reward-model quality, and the policy, against labels.

Run with ``python bench/feedback.py`` (``make bench``); prints ONE JSON object on stdout
(progress on stderr); ``--out PATH`` also writes it to PATH and the curves as PNGs beside it
(``<stem>-spearman.png``, ``<stem>-success.png``, ``<stem>-discomfort.png``).
``docs/results/feedback.json`` and its PNGs are this command's output, never edited::

    python bench/feedback.py --out docs/results/feedback.json

**Part 1: reward-model quality against labels, disagreement vs uniform selection.** For each
seed it rolls out a pool of labelling segments and a set of unseen test segments
(:func:`trainer.preference.segments.rollout_segments`: the mixed behaviours, ``fapl``
preset, ``--humans`` humans, 35-step segments; pool and test from different generators),
scores them with the ground-truth social score (:mod:`trainer.preference.score`), and for
each selection method runs active reward learning
(:func:`trainer.preference.curve.reward_learning_curve`: rounds of ``--per-round`` queries,
the first uniform, a deterministic synthetic rater, warm-started Bradley-Terry refits of a
3-member ensemble reading ``--inputs``, by default ``fapl train``'s: the flat observation
and the step events of :data:`trainer.preference.segments.EVENT_FEATURES`, linear output,
standardised inputs) up to the largest milestone. At each milestone it records the Spearman
correlation of the learnt return with the ground-truth score on the test segments, the
collision AUC and the accuracy on random test pairs; the env's own Eq. 1 return of the test
segments is measured the same way as a reference (``env_reward_*``). Both methods of a seed
share the pool, the test set, the model's initial weights and the generator seeds.

**Part 2: the policy at label milestones, FAPL vs APL.** For each policy seed, ONE FAPL and
ONE APL run (``fapl train --algo fapl|apl --rater synthetic``, in-process) with
``TrainConfig.snapshot_labels`` at the milestones: the policy of milestone M is the agent
at the last step its run had used at most M labels (just before the round that asks past
M; for the last milestone, the total label budget, the agent at the end of the run; a run
whose episodes end before its rounds have asked every label is resumed, bit for bit, with
more episodes: ``episodes_added`` in the JSON, :mod:`trainer.preference.milestones`). Every
snapshot is evaluated (deterministic actions) on the same unseen test cases, ``fapl``
preset, cases ``TEST_FIRST_CASE`` (1000) .. + ``--test-cases`` (never a training reset, apart
from the runs' validation cases; :mod:`trainer.preference.milestones`). Reported per method
and milestone: mean (and std) over seeds of the success rate and the discomfort frequency
(steps with a human inside the comfort distance over all steps, envsim.metrics). Then
``labels_ratio_fapl_over_apl`` = (the first milestone at which FAPL's mean success rate is
>= APL's mean success rate at its last milestone) / (APL's last milestone), null if FAPL
never reaches it (:func:`trainer.preference.milestones.labels_ratio`); the paper claims
<= 2/3. Read it with the success rates: when APL's final success rate is 0 every
milestone reaches it, and the ratio is just the first milestone over the last.

Budgets (``--budget``; any flag overrides its budget's value; the JSON's ``shrunk`` lists
every count ``small`` changes from ``full``):

- ``full``: part 1 with the paper's 3 x 256 network, a pool of 8 x 500 segments and
  milestones 50 .. 1,500; part 2 with 10 humans, the experiment's full APL / FAPL configs
  (:data:`trainer.experiment.budgets.FULL`: 10,000 episodes, FAPL 500 demonstrations +
  3,000 curious-exploration episodes first, 1,500 labels in rounds of 50 every 5,000
  transitions, 3 x 256 reward ensemble), milestones 250/500/1,000/1,500, 3 seeds, 100 test
  cases. Days on the 2-core machine.
- ``small`` (the default, ``make bench``): part 1 with 3 x 64 hidden units, a pool of
  8 x 120 and milestones 100/200/300/500, 3 seeds (2 1/2 minutes idle, up to 8 loaded);
  part 2 with 5 humans, the same milestones 250/500/1,000/1,500 and all 1,500 labels, but
  in rounds of 250 labels every 1,200 transitions (the first at about 2,000 transitions
  for both methods, the last at about 8,000), a 3 x 64 reward ensemble (at most 20 epochs
  per refit), SAC with (64, 64) hidden layers and a 32-wide encoder, one update per 4
  transitions, 110 APL episodes (random actions for the first 2,000 transitions) / 50
  demonstrations + 16 curious-exploration + 110 FAPL episodes, no validation during
  training, no held-out reward diagnostics; 3 seeds (a seed costs about 3 minutes of one
  core: two runs of 1 1/4 to 1 1/2 minutes, most of it SAC updates and reward refits, and
  eight evaluations of a few seconds). Measured: 11 minutes for parts 1 and 2 on the idle
  2-core machine (the JSON's ``wall_s`` and ``cpu_s``; docs/preference.md). The policies
  start to reach the goal only after 1,000 labels: the numbers show the pipeline and the
  shape of the curves, not the paper's result.
- ``tiny``: seconds, for the end-to-end test only (tests/trainer/test_feedback_bench.py).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from trainer.config import REWARD_INPUTS, TrainConfig  # noqa: E402
from trainer.experiment.budgets import SMALL_SAC_SIZES  # noqa: E402

BENCH_START = time.perf_counter()

#: Part 1's settings per budget (each one a flag).
BUDGETS = {
    "small": dict(
        seeds=3,
        pool_per_behaviour=120,
        test_per_behaviour=60,
        milestones="100,200,300,500",
        hidden=64,
        max_epochs=40,
        per_round=50,
    ),
    "full": dict(
        seeds=3,
        pool_per_behaviour=500,
        test_per_behaviour=125,
        milestones="50,100,200,300,500,750,1000,1500",
        hidden=256,
        max_epochs=100,
        per_round=50,
    ),
    "tiny": dict(
        seeds=1,
        pool_per_behaviour=6,
        test_per_behaviour=4,
        milestones="10,20",
        hidden=8,
        max_epochs=3,
        per_round=10,
    ),
}

# Part 2's SAC network at small: the experiment's small one (the default encoder is
# 64-wide, the MLPs 256).
_SMALL_SAC = SMALL_SAC_SIZES
_TINY_SAC = dict(
    hidden_sizes=(16, 16),
    encoder_human_hidden=8,
    encoder_embed_dim=8,
    encoder_attention_hidden=8,
    encoder_robot_dim=8,
)

#: Part 2's settings per budget: the counts (``policy_seeds``, ``policy_humans``,
#: ``policy_milestones`` and ``test_cases`` are flags), the TrainConfig overrides on top of
#: the experiment's full APL / FAPL configs (``train``: both; ``apl`` / ``fapl``: one) and
#: ``sac``: SACConfig overrides on top of TrainConfig's default.
POLICY_BUDGETS: dict[str, dict[str, Any]] = {
    "full": dict(
        policy_seeds=3,
        policy_humans=10,
        policy_milestones="250,500,1000,1500",
        test_cases=100,
        train={},
        apl={},
        fapl={},
        sac={},
    ),
    "small": dict(
        policy_seeds=3,
        policy_humans=5,
        policy_milestones="250,500,1000,1500",
        test_cases=100,
        train=dict(
            labels_per_round=250,
            round_every=1200,
            reward_hidden=64,
            reward_epochs=20,
            heldout_segments=0,
            updates_per_step=0.25,
            eval_every=0,
            checkpoint_every=0,
            checkpoint_minutes=0.0,
            progress=False,
        ),
        # the first round at about 2,000 transitions for both (APL: learning_starts; FAPL:
        # the end of its exploration), then one every round_every: the sixth and last at
        # about 8,000 of the up to ~13,000 (APL) / ~15,000 (FAPL) transitions (episodes
        # time out after 120 steps; shorter ones extend the run: policy_at_milestones)
        apl=dict(episodes=110, learning_starts=2000),
        fapl=dict(
            demos=50,
            exploration_episodes=16,
            temporary_episodes=6,
            episodes=16 + 110,
            learning_starts=1000,
        ),
        sac=_SMALL_SAC,
    ),
    "tiny": dict(
        policy_seeds=1,
        policy_humans=2,
        policy_milestones="10,20,30",
        test_cases=4,
        train=dict(
            labels=30,
            labels_per_round=10,
            round_every=60,
            num_envs=2,
            segment_length=8,
            segment_pool=40,
            reward_members=2,
            reward_hidden=8,
            reward_epochs=2,
            heldout_segments=0,
            learning_starts=40,
            batch_size=16,
            buffer_capacity=3000,
            updates_per_step=0.25,
            eval_every=0,
            checkpoint_every=0,
            checkpoint_minutes=0.0,
            log_every=20,
            progress=False,
        ),
        apl=dict(episodes=5),
        fapl=dict(demos=1, exploration_episodes=2, temporary_episodes=1, episodes=5),
        sac=_TINY_SAC,
    ),
}


def policy_config(budget: str, algo: str, humans: int, seed: int, out: str) -> Any:
    """The :class:`TrainConfig` of a part-2 run: the experiment's full config of ``algo``
    (:func:`trainer.experiment.budgets.train_config`) with ``budget``'s overrides."""
    from dataclasses import asdict

    from trainer.experiment.budgets import FULL, train_config
    from trainer.sac_config import SACConfig

    b = POLICY_BUDGETS[budget]
    base = train_config(FULL, algo, humans, seed, out)
    changes = {**b["train"], **b[algo]}
    if b["sac"]:
        changes["sac"] = SACConfig.from_dict({**asdict(base.sac), **b["sac"]})
    return base.replace(**changes)


def shrunk(budget: str, humans: int) -> list[dict[str, Any]]:
    """What ``budget`` changes from ``full`` (``[{"what", "full", "budget"}]``): part 1's
    settings, part 2's counts, and each part-2 TrainConfig field (resolved configs, the
    same crowd size compared)."""
    from trainer.experiment.budgets import config_changes

    rows = []
    for part, table in (("part 1", BUDGETS), ("part 2", POLICY_BUDGETS)):
        for k, v in table["full"].items():
            if k in ("train", "apl", "fapl", "sac"):
                continue
            if table[budget][k] != v:
                rows.append({"what": f"{part} {k}", "full": v, "budget": table[budget][k]})
    for algo in ("apl", "fapl"):
        rows += config_changes(
            f"part 2 {algo.upper()}",
            policy_config("full", algo, humans, 0, "x").to_dict(),
            policy_config(budget, algo, humans, 0, "x").to_dict(),
        )
    return rows


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def part1(cfg: dict[str, Any], args: argparse.Namespace) -> dict[str, Any]:
    """Reward-model quality against labels (module docstring); the JSON's part-1 keys."""
    from trainer.preference.curve import reward_learning_curve
    from trainer.preference.learn import FitConfig
    from trainer.preference.metrics import collision_auc, spearman
    from trainer.preference.raters import SyntheticRater
    from trainer.preference.score import segment_scores
    from trainer.preference.segments import rollout_segments
    from trainer.preference.synthetic import SyntheticSource

    milestones = [int(m) for m in str(cfg["milestones"]).split(",")]
    methods = args.methods.split(",")
    fit = FitConfig(
        max_epochs=cfg["max_epochs"],
        min_epochs=min(5, cfg["max_epochs"]),
        patience=10,
        normalise=not args.no_normalise,
    )
    started, cpu0 = time.perf_counter(), time.process_time()
    runs = []
    baselines = []
    for seed in range(cfg["seeds"]):
        t0 = time.perf_counter()
        pool = rollout_segments(
            cfg["pool_per_behaviour"],
            np.random.default_rng([seed, 1]),
            humans=args.humans,
            run="pool",
        )
        test = rollout_segments(
            cfg["test_per_behaviour"],
            np.random.default_rng([seed, 2]),
            humans=args.humans,
            run="test",
        )
        scores = {s.segment_id: segment_scores(s) for s in pool.segments}
        test_scores = np.array([segment_scores(s).sum() for s in test.segments])
        _say(
            f"part 1, seed {seed}: {len(pool)} pool and {len(test)} test segments "
            f"({time.perf_counter() - t0:.0f} s)"
        )
        env_rho = spearman(np.array([s.meta.stats.ret for s in test.segments]), test_scores)
        env_auc = collision_auc(np.array([s.meta.stats.ret for s in test.segments]), test.collided)
        baselines.append({"seed": seed, "spearman": env_rho, "collision_auc": env_auc})
        for method in methods:
            t1 = time.perf_counter()
            source = SyntheticSource(
                scores, [SyntheticRater("oracle")], np.random.default_rng([seed, 3])
            )
            points = reward_learning_curve(
                pool.features(inputs=args.inputs),
                [s.segment_id for s in pool.segments],
                test.features(inputs=args.inputs),
                test_scores,
                test.collided,
                source,
                method=method,
                milestones=milestones,
                rng=np.random.default_rng([seed, 4]),
                per_round=cfg["per_round"],
                hidden=cfg["hidden"],
                output=args.output,
                model_seed=seed,
                fit_config=fit,
            )
            runs.append(
                {
                    "seed": seed,
                    "method": method,
                    "seconds": time.perf_counter() - t1,
                    "points": [
                        {
                            "labels": pt.labels,
                            "spearman": pt.spearman,
                            "collision_auc": pt.collision_auc,
                            "test_accuracy": pt.test_accuracy,
                            "best_epoch": pt.fit["best_epoch"],
                            "val_accuracy": pt.fit["val_accuracy"],
                        }
                        for pt in points
                    ],
                }
            )
            last = points[-1]
            _say(
                f"  {method}: spearman {[round(pt.spearman, 3) for pt in points]} "
                f"collision AUC {last.collision_auc:.3f} ({time.perf_counter() - t1:.0f} s)"
            )

    def stat(method: str, key: str) -> dict[str, list[float]]:
        vals = np.array(
            [[pt[key] for pt in r["points"]] for r in runs if r["method"] == method], dtype=float
        )
        return {"mean": vals.mean(0).round(4).tolist(), "std": vals.std(0).round(4).tolist()}

    summary = {
        m: {k: stat(m, k) for k in ("spearman", "collision_auc", "test_accuracy")} for m in methods
    }
    return {
        "spearman_labels": milestones,
        **{f"spearman_{m}": summary[m]["spearman"]["mean"] for m in methods},
        **{f"collision_auc_{m}": summary[m]["collision_auc"]["mean"] for m in methods},
        "summary": summary,
        # the env's handcrafted Eq. 1 return of the same test segments, for comparison
        "env_reward_spearman_mean": float(np.mean([b["spearman"] for b in baselines])),
        "env_reward_collision_auc_mean": float(np.mean([b["collision_auc"] for b in baselines])),
        "env_reward": baselines,
        "runs": runs,
        "part1_wall_s": round(time.perf_counter() - started, 1),
        "part1_cpu_s": round(time.process_time() - cpu0, 1),
    }


def part2(budget: str, pcfg: dict[str, Any], runs_dir: Path) -> dict[str, Any]:
    """The policy at label milestones, FAPL vs APL (module docstring); the JSON's part-2
    keys. Each run's directory (with ``snapshots/``) is ``runs_dir/<algo>-seed<k>``."""
    from trainer.experiment.budgets import TEST_FIRST_CASE
    from trainer.preference.milestones import labels_ratio, policy_at_milestones

    milestones = [int(m) for m in str(pcfg["policy_milestones"]).split(",")]
    humans = pcfg["policy_humans"]
    started, cpu0 = time.perf_counter(), time.process_time()
    runs = []
    for seed in range(pcfg["policy_seeds"]):
        for algo in ("fapl", "apl"):
            t0, c0 = time.perf_counter(), time.process_time()
            out = runs_dir / f"{algo}-seed{seed}"
            cfg = policy_config(budget, algo, humans, seed, str(out))
            result = policy_at_milestones(cfg, milestones, pcfg["test_cases"], TEST_FIRST_CASE)
            points = result["points"]
            short = [p for p in points if p["labels"] != p["milestone"]]
            if short:  # the rounds did not ask exactly up to each milestone
                _say(
                    f"  warning: {algo} seed {seed}: snapshots with fewer labels than their "
                    f"milestone: {[(p['milestone'], p['labels']) for p in short]}"
                )
            pref = result["summary"]["preference"]
            runs.append(
                {
                    "seed": seed,
                    "method": algo,
                    "seconds": round(time.perf_counter() - t0, 1),
                    "cpu_s": round(time.process_time() - c0, 1),
                    "episodes": result["summary"]["episodes"],
                    "episodes_added": result["episodes_added"],
                    "global_step": result["summary"]["global_step"],
                    "updates": result["summary"]["updates"],
                    "labels_used": pref["labels_used"],
                    "relabel_share": pref["last_round"].get("pref_relabel_share"),
                    "points": points,
                }
            )
            _say(
                f"part 2, {algo} seed {seed}: success "
                f"{[round(p['success_rate'], 2) for p in points]}, discomfort "
                f"{[round(p['discomfort_frequency'], 3) for p in points]} at labels "
                f"{[p['labels'] for p in points]} ({time.perf_counter() - t0:.0f} s, "
                f"{time.process_time() - c0:.0f} s CPU, {result['summary']['episodes']} "
                f"episodes; {time.perf_counter() - BENCH_START:.0f} s since the start)"
            )

    def stat(method: str, key: str) -> dict[str, list[float]]:
        vals = np.array(
            [[p[key] for p in r["points"]] for r in runs if r["method"] == method], dtype=float
        )
        return {"mean": vals.mean(0).round(4).tolist(), "std": vals.std(0).round(4).tolist()}

    summary = {
        m: {
            k: stat(m, k)
            for k in ("success_rate", "collision_rate", "timeout_rate", "discomfort_frequency")
        }
        for m in ("fapl", "apl")
    }
    fapl_success = summary["fapl"]["success_rate"]["mean"]
    apl_success = summary["apl"]["success_rate"]["mean"]
    return {
        "labels": milestones,
        "fapl_success": fapl_success,
        "apl_success": apl_success,
        "fapl_discomfort": summary["fapl"]["discomfort_frequency"]["mean"],
        "apl_discomfort": summary["apl"]["discomfort_frequency"]["mean"],
        "labels_ratio_fapl_over_apl": labels_ratio(milestones, fapl_success, apl_success),
        "labels_ratio_definition": (
            "first milestone at which FAPL's mean success rate >= APL's mean success rate at "
            "its last milestone, divided by APL's last milestone; null: never reached"
        ),
        "policy_summary": summary,
        "policy_test_cases": {
            "preset": "fapl",
            "humans": humans,
            "first_case": TEST_FIRST_CASE,
            "cases": pcfg["test_cases"],
        },
        "policy_runs": runs,
        "part2_wall_s": round(time.perf_counter() - started, 1),
        "part2_cpu_s": round(time.process_time() - cpu0, 1),
    }


def plots(out: dict[str, Any], stem: Path) -> list[str]:
    """The curves as PNGs ``<stem>-spearman.png`` (part 1), ``<stem>-success.png`` and
    ``<stem>-discomfort.png`` (part 2): mean over seeds, the band one std."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []

    def band(ax, x, stat, label, color):
        mean, std = np.array(stat["mean"]), np.array(stat["std"])
        ax.plot(x, mean, "o-", label=label, color=color)
        ax.fill_between(x, mean - std, mean + std, alpha=0.2, color=color)

    if "spearman_labels" in out:
        fig, ax = plt.subplots(figsize=(6, 4))
        x = out["spearman_labels"]
        for m, color in zip(out["config"]["methods"], ("C0", "C1", "C2"), strict=False):
            band(ax, x, out["summary"][m]["spearman"], f"Spearman, {m}", color)
        ax.set_xlabel("labels")
        ax.set_ylabel("Spearman of learnt return vs ground truth")
        ax.set_title(f"Reward-model quality ({out['budget']} budget)")
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        path = f"{stem}-spearman.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    if "labels" in out:
        x = out["labels"]
        for key, ylabel, suffix in (
            ("success_rate", "success rate", "success"),
            ("discomfort_frequency", "discomfort frequency", "discomfort"),
        ):
            fig, ax = plt.subplots(figsize=(6, 4))
            for m, color in (("fapl", "C0"), ("apl", "C1")):
                band(ax, x, out["policy_summary"][m][key], m.upper(), color)
            ax.set_xlabel("labels")
            ax.set_ylabel(f"{ylabel} ({out['policy_test_cases']['cases']} unseen cases)")
            ax.set_title(
                f"Policy at label milestones, {out['policy_test_cases']['humans']} humans "
                f"({out['budget']} budget)"
            )
            ax.grid(alpha=0.3)
            ax.legend()
            fig.tight_layout()
            path = f"{stem}-{suffix}.png"
            fig.savefig(path, dpi=100)
            plt.close(fig)
            written.append(path)
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    p.add_argument("--budget", choices=sorted(BUDGETS), default="small")
    p.add_argument("--parts", default="1,2", help="which parts to run: 1, 2 or 1,2")
    p.add_argument("--seeds", type=int, help="part 1's seeds")
    p.add_argument("--pool-per-behaviour", type=int)
    p.add_argument("--test-per-behaviour", type=int)
    p.add_argument("--milestones", help="part 1's label milestones")
    p.add_argument("--hidden", type=int)
    p.add_argument("--max-epochs", type=int)
    p.add_argument("--per-round", type=int)
    p.add_argument("--humans", type=int, default=5, help="part 1's humans")
    p.add_argument("--methods", default="disagreement,uniform")
    p.add_argument(
        "--inputs",
        choices=REWARD_INPUTS,
        default=TrainConfig.reward_inputs,
        help="the reward model's inputs (fapl train --reward-inputs; default: its default)",
    )
    p.add_argument(
        "--output",
        choices=("tanh", "linear"),
        default="linear",
        help="the reward model's output (fapl train --reward-output; tanh: PEBBLE's)",
    )
    p.add_argument(
        "--no-normalise",
        action="store_true",
        help="do not standardise the model's inputs at the first fit (FitConfig.normalise)",
    )
    p.add_argument(
        "--policy-seeds", type=int, help="part 2's seeds (one FAPL and one APL run each)"
    )
    p.add_argument("--policy-humans", type=int, help="part 2's humans")
    p.add_argument("--policy-milestones", help="part 2's label milestones, e.g. 250,500")
    p.add_argument("--test-cases", type=int, help="part 2's unseen test cases")
    p.add_argument("--runs", help="keep part 2's run directories here (default: a temporary one)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: share the cores)")
    p.add_argument("--out", help="also write the JSON here, and the PNGs beside it")
    args = p.parse_args(argv)
    parts = {int(x) for x in args.parts.split(",")}
    if not parts or not parts <= {1, 2}:
        p.error(f"--parts: 1, 2 or 1,2, got {args.parts!r}")
    cfg = dict(BUDGETS[args.budget])
    for key in cfg:
        value = getattr(args, key)
        if value is not None:
            cfg[key] = value
    pcfg = dict(POLICY_BUDGETS[args.budget])
    for key in ("policy_seeds", "policy_humans", "policy_milestones", "test_cases"):
        value = getattr(args, key)
        if value is not None:
            pcfg[key] = value

    import torch

    from fapl.machine import cpu_info

    torch.set_num_threads(args.threads)
    started, cpu_started = time.perf_counter(), time.process_time()
    load_start = os.getloadavg()[0]
    out: dict[str, Any] = {
        "benchmark": "feedback (part 1: reward-model quality; part 2: policy at label milestones)",
        "command": "python bench/feedback.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "budget": args.budget,
        "parts": sorted(parts),
        "config": cfg
        | {
            "humans": args.humans,
            "methods": args.methods.split(","),
            "threads": args.threads,
            "inputs": args.inputs,
            "output": args.output,
            "normalise": not args.no_normalise,
        },
        "policy_config": {
            k: v for k, v in pcfg.items() if k not in ("train", "apl", "fapl", "sac")
        },
        "shrunk": shrunk(args.budget, int(pcfg["policy_humans"])),
    }
    if 1 in parts:
        out.update(part1(cfg, args))
    if 2 in parts:
        runs_dir = Path(args.runs) if args.runs else Path(tempfile.mkdtemp(prefix="feedback-"))
        runs_dir.mkdir(parents=True, exist_ok=True)
        try:
            out.update(part2(args.budget, pcfg, runs_dir))
        finally:
            if not args.runs:
                shutil.rmtree(runs_dir, ignore_errors=True)
    info = cpu_info()
    out.update(
        {
            "wall_s": round(time.perf_counter() - started, 1),
            # this process's CPU time: about the wall time on an idle machine (one thread)
            "cpu_s": round(time.process_time() - cpu_started, 1),
            "load_average_at_start": load_start,
            "load_average_at_end": os.getloadavg()[0],
            "date": datetime.now(UTC).isoformat(timespec="seconds"),
            "cpu": info["cpu_model"],
            **info,
        }
    )
    if args.out:
        stem = Path(args.out).with_suffix("")
        out["plots"] = [os.path.basename(x) for x in plots(out, stem)]
    from trainer.experiment.paper import jsonable

    text = json.dumps(jsonable(out), indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
