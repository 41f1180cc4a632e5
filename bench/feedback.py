"""Benchmark: feedback efficiency of reward learning (issue 10, part 1: reward-model quality).

Run with ``python bench/feedback.py`` (``make bench``); prints ONE JSON object on stdout
(progress on stderr). For each seed it rolls out a pool of labelling segments and a set of
unseen test segments (:func:`trainer.preference.segments.rollout_segments`: the mixed
behaviours, ``fapl`` preset, ``--humans`` humans, 35-step segments; pool and test from
different generators), scores them with the ground-truth social score
(:mod:`trainer.preference.score`), and for each selection method runs active reward learning
(:func:`trainer.preference.curve.reward_learning_curve`: rounds of ``--per-round`` queries,
the first uniform, a deterministic synthetic rater, warm-started Bradley-Terry refits of a
3-member ensemble reading ``--inputs``, by default ``fapl train``'s: the flat observation
and the step events of :data:`trainer.preference.segments.EVENT_FEATURES`, linear output,
standardised inputs) up to the largest milestone. At each milestone it records the Spearman
correlation of the learnt return with the ground-truth score on the test segments, the
collision AUC and the accuracy on random test pairs; the env's own Eq. 1 return of the test
segments is measured the same way as a reference (``env_reward_*``). Both methods of a seed share the pool,
the test set, the model's initial weights and the generator seeds.

Budgets: ``--budget small`` (the default; 3 seeds, a pool of 8 x 120 segments, 3 x 64
hidden units, milestones 100/200/300/500) finishes in well under 30 minutes on the 2-core
dev machine; ``--budget full`` uses the paper's 3 x 256 network, a pool of 8 x 500
segments and milestones up to 1,500 (hours on that machine). Any flag overrides its budget.

Part 2 of the issue's benchmark (policy success and discomfort at label milestones, FAPL vs
APL) needs the FAPL/APL loops and is not here yet.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from datetime import UTC, datetime

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from trainer.config import REWARD_INPUTS, TrainConfig  # noqa: E402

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
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n", 1)[0])
    p.add_argument("--budget", choices=sorted(BUDGETS), default="small")
    p.add_argument("--seeds", type=int)
    p.add_argument("--pool-per-behaviour", type=int)
    p.add_argument("--test-per-behaviour", type=int)
    p.add_argument("--milestones")
    p.add_argument("--hidden", type=int)
    p.add_argument("--max-epochs", type=int)
    p.add_argument("--per-round", type=int)
    p.add_argument("--humans", type=int, default=5)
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
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: share the cores)")
    p.add_argument("--out", help="also write the JSON here")
    args = p.parse_args(argv)
    cfg = dict(BUDGETS[args.budget])
    for key in cfg:
        value = getattr(args, key)
        if value is not None:
            cfg[key] = value

    import torch

    from fapl.machine import cpu_info
    from trainer.preference.curve import reward_learning_curve
    from trainer.preference.learn import FitConfig
    from trainer.preference.metrics import collision_auc, spearman
    from trainer.preference.raters import SyntheticRater
    from trainer.preference.score import segment_scores
    from trainer.preference.segments import rollout_segments
    from trainer.preference.synthetic import SyntheticSource

    torch.set_num_threads(args.threads)
    milestones = [int(m) for m in str(cfg["milestones"]).split(",")]
    methods = args.methods.split(",")
    fit = FitConfig(
        max_epochs=cfg["max_epochs"], min_epochs=5, patience=10, normalise=not args.no_normalise
    )
    started = time.perf_counter()
    load_start = os.getloadavg()[0]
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
        print(
            f"seed {seed}: {len(pool)} pool and {len(test)} test segments "
            f"({time.perf_counter() - t0:.0f} s)",
            file=sys.stderr,
            flush=True,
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
            print(
                f"  {method}: spearman {[round(pt.spearman, 3) for pt in points]} "
                f"collision AUC {last.collision_auc:.3f} ({time.perf_counter() - t1:.0f} s)",
                file=sys.stderr,
                flush=True,
            )

    def stat(method: str, key: str) -> dict[str, list[float]]:
        vals = np.array(
            [[pt[key] for pt in r["points"]] for r in runs if r["method"] == method], dtype=float
        )
        return {"mean": vals.mean(0).round(4).tolist(), "std": vals.std(0).round(4).tolist()}

    summary = {
        m: {k: stat(m, k) for k in ("spearman", "collision_auc", "test_accuracy")} for m in methods
    }
    out = {
        "benchmark": "feedback (part 1: reward-model quality)",
        "command": "python bench/feedback.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "budget": args.budget,
        "config": cfg
        | {
            "humans": args.humans,
            "methods": methods,
            "threads": args.threads,
            "inputs": args.inputs,
            "output": args.output,
            "normalise": not args.no_normalise,
        },
        "spearman_labels": milestones,
        **{f"spearman_{m}": summary[m]["spearman"]["mean"] for m in methods},
        **{f"collision_auc_{m}": summary[m]["collision_auc"]["mean"] for m in methods},
        "summary": summary,
        # the env's handcrafted Eq. 1 return of the same test segments, for comparison
        "env_reward_spearman_mean": float(np.mean([b["spearman"] for b in baselines])),
        "env_reward_collision_auc_mean": float(np.mean([b["collision_auc"] for b in baselines])),
        "env_reward": baselines,
        "runs": runs,
        "wall_s": round(time.perf_counter() - started, 1),
        "load_average_at_start": load_start,
        "load_average_at_end": os.getloadavg()[0],
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        **cpu_info(),
    }
    text = json.dumps(out, indent=1)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
