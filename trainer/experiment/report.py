"""The experiment's report: ``report.md``, ``results.json`` and the PNG plots.

- **Table 1** (the paper's): navigation time (mean over successful episodes, s) and
  discomfort frequency (pooled over all steps, 0.3 m margin; docs/envsim.md) per method and
  crowd size, each with its 95% bootstrap interval, the paper's value beside it
  (:mod:`trainer.experiment.reference`); ``table1.png``.
- **Fig. 5** (the paper's): success / collision / time-out rates per method and setting;
  ``fig5.png`` (stacked bars). The paper prints no numbers for it.
- **Learning curves** per method (``curve-<method>.png``): success rate and discomfort
  frequency of the training episodes over windows of the budget's ``curve_window``.
- the shape checks the paper's text claims, the runs (seeds, wall times, attempts), the
  CPU, the command, the date, and what the budget shrank.

Every number in report.md comes from results.json's runs; nothing is typed in.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from trainer.experiment.budgets import TEST_FIRST_CASE, Budget, shrunk
from trainer.experiment.paper import LABELS, METHODS, write_json
from trainer.experiment.reference import paper_value

__all__ = ["write_report", "fmt"]

_COLORS = {
    "orca": "#7f7f7f",
    "cadrl": "#2ca02c",
    "sarl": "#ff7f0e",
    "rgl": "#1f77b4",
    "rgl-mp": "#17becf",
    "apl": "#d62728",
    "fapl": "#9467bd",
}


#: Either RGL row (the value network alone, or with its model-predictive search) stands
#: for the paper's RGL in the shape checks.
_RGL = ("rgl", "rgl-mp")


def fmt(value: float | None, digits: int) -> str:
    """A number as the report prints it ("n/a" for None / NaN)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"{value:.{digits}f}"


def _cell(run: dict[str, Any], key: str, digits: int) -> str:
    v = run["metrics"][key]
    iv = run["intervals"].get(key)
    if v is None:
        return "n/a"
    band = "" if iv is None else f" [{fmt(iv[0], digits)}, {fmt(iv[1], digits)}]"
    return fmt(v, digits) + band


def _table1(runs: dict[str, dict], humans: tuple[int, ...], key: str, quantity: str, digits: int):
    head = "| method | " + " | ".join(f"{n} humans | paper" for n in humans) + " |"
    rule = "|---|" + "---|---|" * len(humans)
    lines = [head, rule]
    for m in METHODS:
        cells = []
        for n in humans:
            run = runs.get(f"{m}-{n}")
            cells.append("—" if run is None else _cell(run, key, digits))
            cells.append(fmt(paper_value(m, quantity, n), digits) if m != "orca" else "—")
        lines.append(f"| {LABELS[m]} | " + " | ".join(cells) + " |")
    return lines


def _fig5(runs: dict[str, dict], humans: tuple[int, ...]) -> list[str]:
    lines = [
        "| method | humans | success | collision | time-out | test cases |",
        "|---|---|---|---|---|---|",
    ]
    for n in humans:
        for m in METHODS:
            run = runs.get(f"{m}-{n}")
            if run is None:
                continue
            cells = [_cell(run, k, 3) for k in ("success_rate", "collision_rate", "timeout_rate")]
            lines.append(
                f"| {LABELS[m]} | {n} | " + " | ".join(cells) + f" | {run['metrics']['episodes']} |"
            )
    return lines


#: A method that times out in at least this share of the test cases has not learnt to reach
#: the goal: its low discomfort is that of a robot that keeps away (the paper's "lazy
#: behaviors, e.g., waiting still for all pedestrians to pass").
LAZY_TIMEOUT = 0.5


def _invocations(invocations: list[dict[str, Any]]) -> list[str]:
    """One line per invocation when the runs come from more than one (a resumed or re-run
    experiment): when, which code, how long."""
    if len(invocations) < 2:
        return [f"- code: {invocations[-1].get('code') or 'unknown (not a git checkout)'}"]
    lines = [f"- {len(invocations)} invocations into this directory:"]
    for inv in invocations:
        lines.append(
            f"  - {inv['date']}: humans {','.join(map(str, inv['humans']))}, code "
            f"{inv.get('code') or 'not recorded'}, wall {_hms(inv.get('wall_s', 0.0))}"
        )
    return lines


def _shape(runs: dict[str, dict], humans: tuple[int, ...]) -> list[str]:
    """The paper's claims about Table 1, checked on our numbers; where one differs, what in
    the numbers says why (a time-out rate, the successes a mean time rests on)."""
    lines = []
    for n in humans:
        metrics = {m: runs[f"{m}-{n}"]["metrics"] for m in METHODS[1:]}
        disc = {m: v["discomfort_frequency"] for m, v in metrics.items()}
        time = {m: v["mean_success_time"] for m, v in metrics.items()}
        lowest = min(disc, key=disc.get)
        timed = {m: t for m, t in time.items() if t is not None}
        fastest = min(timed, key=timed.get) if timed else None
        most = max(disc, key=disc.get)
        between = min(disc["rgl"], disc["fapl"]) <= disc["sarl"] <= max(disc["rgl"], disc["fapl"])
        lazy = [m for m, v in metrics.items() if v["timeout_rate"] >= LAZY_TIMEOUT]
        held = (
            "differs"
            if lowest != "fapl"
            else "holds"
            if lowest not in lazy
            else ("holds, but only by not navigating")
        )
        lines.append(
            f"- {n} humans: lowest discomfort **{LABELS[lowest]}** (paper: FAPL) — "
            f"{held}; fastest "
            f"**{LABELS[fastest] if fastest else 'none (no successes)'}** and most intrusive "
            f"**{LABELS[most]}** (paper: RGL both) — "
            f"{'holds' if fastest in _RGL and most in _RGL else 'differs'}; SARL's discomfort "
            f"between RGL's and FAPL's — {'holds' if between else 'differs'}."
        )
        if lazy:
            lines.append(
                "  - did not learn to reach the goal (time-out rate ≥ "
                f"{LAZY_TIMEOUT:.0%}): "
                + ", ".join(
                    f"{LABELS[m]} (time-out {metrics[m]['timeout_rate']:.0%}, success "
                    f"{metrics[m]['success_rate']:.0%})"
                    for m in lazy
                )
                + "; their discomfort is that of a robot that keeps away, not of one that "
                "navigates politely"
                + (
                    f", so the lowest discomfort ({LABELS[lowest]}) says nothing about comfort"
                    if lowest in lazy
                    else ""
                )
            )
        if fastest is not None:
            successes = round(metrics[fastest]["success_rate"] * metrics[fastest]["episodes"])
            lines.append(
                f"  - the fastest mean time ({LABELS[fastest]}, {timed[fastest]:.2f} s) is over "
                f"its {successes} successful test case{'s' * (successes != 1)}"
                + (
                    "; " + ", ".join(f"{LABELS[m]} has none" for m in time if time[m] is None)
                    if len(timed) < len(time)
                    else ""
                )
            )
    return lines


def _plots(out: Path, runs: dict[str, dict], humans: tuple[int, ...]) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    written = []
    x = np.arange(len(humans))
    width = 0.8 / len(METHODS)

    # Table 1: time and discomfort, ours with intervals, the paper's as black ticks
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, key, quantity, title in (
        (axes[0], "mean_success_time", "time", "navigation time (s, successes)"),
        (axes[1], "discomfort_frequency", "discomfort", "discomfort frequency"),
    ):
        for j, m in enumerate(METHODS):
            vals, lo, hi, paper = [], [], [], []
            for n in humans:
                r = runs[f"{m}-{n}"]
                v = r["metrics"][key]
                iv = r["intervals"].get(key)
                vals.append(np.nan if v is None else v)
                lo.append(0.0 if v is None or iv is None else v - iv[0])
                hi.append(0.0 if v is None or iv is None else iv[1] - v)
                p = paper_value(m, quantity, n)
                paper.append(np.nan if p is None else p)
            pos = x - 0.4 + width * (j + 0.5)
            ax.bar(pos, vals, width, yerr=[lo, hi], color=_COLORS[m], label=LABELS[m], capsize=2)
            ax.plot(pos, paper, "k_", markersize=10, markeredgewidth=2)
        ax.set_xticks(x, [f"{n} humans" for n in humans])
        ax.set_title(title)
    axes[0].plot([], [], "k_", markersize=10, markeredgewidth=2, label="paper")
    axes[0].legend(fontsize=8)
    fig.suptitle("Table 1: ours (bars, 95% bootstrap intervals) and the paper's (black ticks)")
    fig.tight_layout()
    fig.savefig(out / "table1.png", dpi=100)
    plt.close(fig)
    written.append("table1.png")

    # Fig. 5: outcome rates per setting, stacked
    fig, axes = plt.subplots(1, len(humans), figsize=(4.5 * len(humans), 4), squeeze=False)
    for ax, n in zip(axes[0], humans, strict=True):
        bottom = np.zeros(len(METHODS))
        for key, color, label in (
            ("success_rate", "#2ca02c", "success"),
            ("collision_rate", "#d62728", "collision"),
            ("timeout_rate", "#bcbd22", "time-out"),
        ):
            v = np.array([runs[f"{m}-{n}"]["metrics"][key] for m in METHODS])
            ax.bar([LABELS[m] for m in METHODS], v, bottom=bottom, color=color, label=label)
            bottom += v
        ax.set_ylim(0, 1)
        ax.set_title(f"{n} humans")
        ax.tick_params(axis="x", labelsize=8)
    axes[0][0].legend(fontsize=8)
    fig.suptitle("Fig. 5: success / collision / time-out on the test cases")
    fig.tight_layout()
    fig.savefig(out / "fig5.png", dpi=100)
    plt.close(fig)
    written.append("fig5.png")

    # learning curves, one figure per method (a line per crowd size)
    for m in METHODS[1:]:
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
        for n in humans:
            curve = runs[f"{m}-{n}"]["learning_curve"]
            ep = [p["episode"] for p in curve]
            axes[0].plot(ep, [p["success_rate"] for p in curve], marker=".", label=f"{n} humans")
            axes[1].plot(ep, [p["discomfort_frequency"] for p in curve], marker=".")
        axes[0].set_title(f"{LABELS[m]}: success rate")
        axes[1].set_title(f"{LABELS[m]}: discomfort frequency")
        for ax in axes:
            ax.set_xlabel("training episode")
        axes[0].set_ylim(-0.02, 1.02)
        axes[0].legend(fontsize=8)
        fig.tight_layout()
        name = f"curve-{m}.png"
        fig.savefig(out / name, dpi=100)
        plt.close(fig)
        written.append(name)
    return written


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def _where(invocation: dict[str, Any], runs: dict[str, dict[str, Any]]) -> list[str]:
    """The header line naming the workers, when this invocation ran the runs as jobs."""
    if "service" not in invocation:
        return []
    by: dict[str, list[str]] = {}
    for name, r in runs.items():
        if "job" in r:
            by.setdefault(r["job"]["worker"], []).append(name)
    workers = "; ".join(f"{w}: {', '.join(names)}" for w, names in sorted(by.items()))
    return [
        f"- runs: jobs of the service at {invocation['service']} (the CPU above is the "
        f"submitting host's); run by this invocation's workers: {workers or 'none'}"
    ]


def write_report(
    out: Path,
    budget: Budget,
    humans: tuple[int, ...],
    seed: int,
    results: list[dict[str, Any]],
    meta: dict[str, Any],
) -> dict[str, Any]:
    """Write results.json, the PNGs and report.md into ``out``; returns results.json's
    content."""
    runs = {f"{r['method']}-{r['humans']}": r for r in results}
    last = meta["invocations"][-1]
    shrank = shrunk(budget, humans[0], seed)
    payload = {
        "budget": budget.to_dict(),
        "seed": seed,
        "humans": list(humans),
        "test_cases": {"scenario": "fapl", "first": TEST_FIRST_CASE, "count": budget.test_episodes},
        "invocations": meta["invocations"],
        "shrunk": shrank,
        "runs": runs,
    }
    write_json(out / "results.json", payload)
    pngs = _plots(out, runs, humans)

    cpu = last["cpu"]
    k = budget.test_episodes
    md = [
        f"# The paper's experiment, budget `{budget.name}`",
        "",
        f"- command: `{last['command']}`",
        f"- date: {last['date']} (this invocation; all: results.json `invocations`)",
        *_invocations(meta["invocations"]),
        f"- CPU: {cpu['cpu_model']} ({cpu['cpu_count']} CPUs usable; flags "
        f"{', '.join(cpu['cpu_flags']) or 'none'})",
        *_where(last, runs),
        f"- seed: {seed} for every training run (networks, environments, demonstrations, "
        "rater); test cases: the `fapl` preset's cases "
        f"{TEST_FIRST_CASE}..{TEST_FIRST_CASE + k - 1} (`default_rng([2022, k])`), the same "
        "for every method, never a training or validation episode",
        f"- wall time of this invocation: {_hms(last.get('wall_s', 0.0))}; of all runs "
        f"(training + evaluation, over every attempt): "
        f"{_hms(sum(r['train_wall_s'] + r['eval_wall_s'] for r in results))}",
        "- baselines look ahead with the robot's own prediction of the humans it tracks "
        "(`query_env = False`), not the simulator's true next states (docs/baselines.md)",
        "",
        "## Table 1: navigation time and discomfort frequency",
        "",
        f"Ours on {k} test cases per crowd size, with 95% bootstrap intervals; the paper's "
        "Table 1 beside (the paper leaves ORCA out). Time: mean over successful episodes, s.",
        "",
        "Time (s):",
        "",
        *_table1(runs, humans, "mean_success_time", "time", 2),
        "",
        "Discomfort frequency (share of steps with a human closer than 0.3 m):",
        "",
        *_table1(runs, humans, "discomfort_frequency", "discomfort", 3),
        "",
        "![Table 1](table1.png)",
        "",
        "## Fig. 5: success, collision and time-out rates",
        "",
        "The paper's Fig. 5 is a plot without printed numbers; ours:",
        "",
        *_fig5(runs, humans),
        "",
        "![Fig. 5](fig5.png)",
        "",
        "## The paper's claims, on our numbers",
        "",
        *_shape(runs, humans),
        "",
        "## Learning curves",
        "",
        f"Training episodes in windows of {budget.curve_window} (the paper's Fig. 4: 500): "
        "success rate and pooled discomfort frequency. Baselines: their RL episodes; APL and "
        "FAPL: every online episode (FAPL's first ones are its curious exploration).",
        "",
        *[f"![{p}]({p})" for p in pngs if p.startswith("curve-")],
        "",
        "## Runs",
        "",
        "| run | seed | training (h:mm:ss) | evaluation | CPU time (both) | attempts | finished |",
        "|---|---|---|---|---|---|---|",
        *[
            f"| {name} | {r['seed']} | {_hms(r['train_wall_s'])} | {_hms(r['eval_wall_s'])} | "
            f"{_hms(r['train_cpu_s'] + r['eval_cpu_s'])} | {r['attempts']} | {r['finished']} |"
            for name, r in runs.items()
        ],
        "",
        "Wall-clock time, and this process's CPU time: on a machine shared with other work "
        "the first is longer; the runs use one thread, so the CPU time is about what an idle "
        "machine takes.",
        "",
        "Each run's directory: `runs/<run>/` (its configuration in `run.json`, the test "
        "evaluation with every episode in `eval.json`).",
        "",
        f"## What the `{budget.name}` budget shrank",
        "",
    ]
    if shrank:
        md += ["| count | full (the paper's) | this budget |", "|---|---|---|"]
        md += [f"| {r['what']} | {r['full']} | {r['budget']} |" for r in shrank]
    else:
        md.append("Nothing: the paper's counts.")
    (out / "report.md").write_text("\n".join(md) + "\n")
    return payload
