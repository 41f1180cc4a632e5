"""The paper's experiment: train CADRL, SARL, RGL, RGL's model-predictive variant (d = 2,
w = 2), APL and FAPL per crowd size, evaluate them and ORCA on the same unseen test cases,
then write the report (:mod:`.report`).

Layout of ``OUT``::

    experiment.json           budget, seed, every invocation (command, date, CPU, wall time)
    runs/<method>-<humans>/   one run each (ORCA: its evaluation only)
        (training output)     baselines: <model>.pt, <model>-summary.json;
                              APL / FAPL: fapl train's run directory (config.json,
                              metrics.csv, checkpoint/, best_agent.pt, summary.json)
        eval.json             the test evaluation, fapl eval's JSON
        wall.json             seconds spent training / evaluating, over all attempts
        run.json              written last: the run is finished
        job.json, train.log, train.lock   a run that was a job (--url): the worker's
    report.md, results.json, *.png

Resuming (run the same command again): a run with ``run.json`` is skipped; an APL / FAPL
run whose training stopped resumes from its checkpoint (``fapl train --resume``: the same
result as a run that never stopped); a baseline whose training stopped starts again from
scratch (``fapl baseline`` has no checkpoint; its training is the cheaper part); a run
whose training finished but whose evaluation did not is only evaluated.

Where the runs run: one after the other in this process (:meth:`Experiment.run_all`), or
as jobs of the labelling service's workers (``--url``: :mod:`trainer.experiment.jobs`, one
``experiment-run`` job per unfinished run); either way each run is :meth:`Experiment.run_one`
into the same directory, so both give the same results.

Test cases: ``fapl`` cases ``TEST_FIRST_CASE ..`` + test_episodes (the same for every
method; each training run validates on cases 0 .. eval_episodes - 1).
"""

from __future__ import annotations

import datetime
import json
import math
import os
import shutil
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from trainer.experiment.budgets import TEST_FIRST_CASE, Budget, baseline_config, train_config

__all__ = [
    "METHODS",
    "Run",
    "plan",
    "run_experiment",
    "run_single",
    "ExperimentMismatch",
    "learning_curve",
]

#: The methods in table order.
METHODS = ("orca", "cadrl", "sarl", "rgl", "rgl-mp", "apl", "fapl")
BASELINES = ("cadrl", "sarl", "rgl", "rgl-mp")
LABELS = {"orca": "ORCA", "cadrl": "CADRL", "sarl": "SARL", "rgl": "RGL", "apl": "APL"}
LABELS["rgl-mp"] = "RGL (d=2, w=2)"
LABELS["fapl"] = "FAPL"


class ExperimentMismatch(ValueError):
    """``OUT`` holds an experiment with another budget or seed."""


@dataclass(frozen=True)
class Run:
    method: str
    humans: int

    @property
    def name(self) -> str:
        return f"{self.method}-{self.humans}"


def plan(humans: tuple[int, ...]) -> list[Run]:
    """Every run, crowd size by crowd size, cheapest method first."""
    return [Run(m, n) for n in humans for m in METHODS]


def _now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


def jsonable(value: Any) -> Any:
    """``value`` with infinite floats as "inf" / "-inf" strings (strict JSON has none; a
    config's ``rater_beta`` is inf), tuples as lists."""
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    return value


def write_json(path: Path, payload: Any) -> None:
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(jsonable(payload), indent=1, allow_nan=False) + "\n")
    os.replace(tmp, path)


def code_version() -> str | None:
    """The commit of the checkout this code runs from (``+`` if it has uncommitted
    changes), or None outside a git checkout."""
    import subprocess

    here = Path(__file__).resolve().parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True, timeout=10
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=here, capture_output=True, text=True, timeout=10,
        )  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    if commit.returncode != 0:
        return None
    return commit.stdout.strip() + ("+" if dirty.returncode == 0 and dirty.stdout.strip() else "")


def _hms(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class _Wall:
    """Seconds spent per phase of a run, kept in ``wall.json`` across attempts (an
    interrupted attempt's time counts too): wall-clock ``<phase>_s`` and this process's CPU
    time ``<phase>_cpu_s`` (on a machine shared with other work the two differ; the runs
    are single-threaded, so CPU time is about the wall time on an idle machine)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data = json.loads(path.read_text()) if path.is_file() else {}
        self.data.setdefault("attempts", 0)
        self.data["attempts"] += 1

    def timed(self, phase: str, fn: Callable[[], Any]) -> Any:
        t0, c0 = time.monotonic(), time.process_time()
        try:
            return fn()
        finally:
            for key, dt in (
                (f"{phase}_s", time.monotonic() - t0),
                (f"{phase}_cpu_s", time.process_time() - c0),
            ):
                self.data[key] = self.data.get(key, 0.0) + dt
            write_json(self.path, self.data)


def learning_curve(method: str, run_dir: Path, window: int) -> list[dict[str, float]]:
    """The run's training episodes as the paper's Fig. 4 points (success rate, pooled
    discomfort frequency over ``window``-episode windows); [] for ORCA."""
    from trainer.baselines.train import learning_curve as windows

    if method in BASELINES:
        s = json.loads((run_dir / f"{method}-summary.json").read_text())
        episodes = list(zip(s["rl_outcomes"], s["rl_steps"], s["rl_discomfort_steps"], strict=True))
        return windows(episodes, window)
    if method in ("apl", "fapl"):
        from trainer.logging import read_metrics

        keys = ("charts/episodic_success", "charts/episodic_length", "charts/episodic_discomfort")
        cols: dict[str, list[float]] = {k: [] for k in keys}
        for _, key, value in read_metrics(run_dir):
            if key in cols:
                cols[key].append(value)
        episodes = [
            ("success" if s else "other", int(n), int(round(d * n)))
            for s, n, d in zip(*cols.values(), strict=True)
        ]
        return windows(episodes, window)
    return []


def _check_same(out: Path, budget: Budget, seed: int) -> dict[str, Any]:
    path = out / "experiment.json"
    want = {"budget": budget.to_dict(), "seed": seed}
    if not path.is_file():
        return {**want, "invocations": []}
    have = json.loads(path.read_text())
    mine = {**budget.to_dict(), "humans": None}
    theirs = {**have["budget"], "humans": None}
    if theirs != mine or have["seed"] != seed:
        raise ExperimentMismatch(
            f"{out} holds a '{have['budget']['name']}' experiment with seed {have['seed']} "
            f"(or other counts); run it with the same --budget and --seed, or choose another --out"
        )
    return have


class Experiment:
    """Runs the plan into ``out``; ``say`` gets the progress lines."""

    def __init__(
        self,
        out: Path,
        budget: Budget,
        humans: tuple[int, ...],
        seed: int,
        say: Callable,
        runs: list[Run] | None = None,
    ) -> None:
        self.out = Path(out)
        self.budget = budget
        self.humans = humans
        self.seed = seed
        self.say = say
        self.runs = plan(humans) if runs is None else runs
        self.t0 = time.monotonic()

    def run_dir(self, run: Run) -> Path:
        return self.out / "runs" / run.name

    def finished(self, run: Run) -> dict[str, Any] | None:
        """The run's run.json, if it finished."""
        final = self.run_dir(run) / "run.json"
        return json.loads(final.read_text()) if final.is_file() else None

    def _line(self, i: int, run: Run, text: str) -> None:
        self.say(
            f"[{i}/{len(self.runs)}] {run.name}: {text} (elapsed {_hms(time.monotonic() - self.t0)})"
        )

    def run_all(self) -> list[dict[str, Any]]:
        done = []
        for i, run in enumerate(self.runs, 1):
            done.append(self.run_one(i, run))
        return done

    def run_one(self, i: int, run: Run) -> dict[str, Any]:
        d = self.run_dir(run)
        final = d / "run.json"
        if final.is_file():
            self._line(i, run, f"finished earlier, skipped ({final})")
            return json.loads(final.read_text())
        d.mkdir(parents=True, exist_ok=True)
        wall = _Wall(d / "wall.json")
        started = _now()
        config: dict[str, Any] = {}
        if run.method != "orca":
            config = wall.timed("train", lambda: self._train(i, run, d))
        policy = self._policy(run, d)
        self._line(i, run, f"evaluating on {self.budget.test_episodes} test cases ...")
        report = wall.timed("eval", lambda: self._evaluate(run, policy))
        payload = report.to_json()
        write_json(d / "eval.json", payload)
        result = {
            "method": run.method,
            "humans": run.humans,
            "seed": self.seed,
            "budget": self.budget.name,
            "config": config,
            "test_cases": [TEST_FIRST_CASE, TEST_FIRST_CASE + self.budget.test_episodes - 1],
            "metrics": payload["metrics"],
            "intervals": payload["intervals"],
            "learning_curve": learning_curve(run.method, d, self.budget.curve_window),
            "train_wall_s": wall.data.get("train_s", 0.0),
            "eval_wall_s": wall.data.get("eval_s", 0.0),
            "train_cpu_s": wall.data.get("train_cpu_s", 0.0),
            "eval_cpu_s": wall.data.get("eval_cpu_s", 0.0),
            "attempts": wall.data["attempts"],
            "started": started,
            "finished": _now(),
        }
        write_json(final, result)
        m = payload["metrics"]
        self._line(
            i,
            run,
            f"done: success {m['success_rate']:.2f} collision {m['collision_rate']:.2f} "
            f"time-out {m['timeout_rate']:.2f} discomfort {m['discomfort_frequency']:.3f}; "
            f"train {_hms(result['train_wall_s'])} eval {_hms(result['eval_wall_s'])} "
            f"(CPU {_hms(result['train_cpu_s'] + result['eval_cpu_s'])})",
        )
        return result

    # --- training -------------------------------------------------------------------------
    def _train(self, i: int, run: Run, d: Path) -> dict[str, Any]:
        if run.method in BASELINES:
            return self._train_baseline(i, run, d)
        return self._train_preference(i, run, d)

    def _train_baseline(self, i: int, run: Run, d: Path) -> dict[str, Any]:
        from trainer.baselines.train import train_baseline

        cfg = baseline_config(self.budget, run.method, run.humans, self.seed)
        summary_path = d / f"{run.method}-summary.json"
        if summary_path.is_file():
            self._line(i, run, "trained earlier")
            return cfg.to_dict()
        if any(d.glob(f"{run.method}.pt*")):
            self._line(i, run, "an unfinished training run: starting it again from scratch")
            for p in d.glob(f"{run.method}.pt*"):
                p.unlink()
        self._line(
            i,
            run,
            f"training: {cfg.il_episodes} IL + {cfg.rl_episodes} RL episodes, "
            f"{run.humans} humans ...",
        )
        every = max(1, cfg.rl_episodes // 10)
        seen: list[str] = []

        def log(episode: int, outcome: str) -> None:
            seen.append(outcome)
            if episode % every == 0:
                tail = seen[-every:]
                rate = sum(o == "success" for o in tail) / len(tail)
                self._line(
                    i,
                    run,
                    f"RL episode {episode}/{cfg.rl_episodes}, success {rate:.2f} over the last "
                    f"{len(tail)}",
                )

        _, summary = train_baseline(cfg, d, log=log)
        # the summary last: it marks the training as finished
        write_json(summary_path, summary)
        return cfg.to_dict()

    def _train_preference(self, i: int, run: Run, d: Path) -> dict[str, Any]:
        from trainer.checkpoint import has_checkpoint
        from trainer.train import train

        cfg = train_config(self.budget, run.method, run.humans, self.seed, str(d))
        if (d / "summary.json").is_file():
            self._line(i, run, "trained earlier")
            return cfg.to_dict()
        resume = has_checkpoint(d)
        what = "resuming from its checkpoint" if resume else "training"
        self._line(
            i,
            run,
            f"{what}: {cfg.episodes} episodes, {cfg.labels} synthetic-rater labels, "
            f"{run.humans} humans ...",
        )
        if not resume:
            # leftovers of an attempt stopped before its first checkpoint
            for name in ("metrics.csv", "tb", "best_agent.pt"):
                p = d / name
                if p.is_dir():
                    shutil.rmtree(p)
                else:
                    p.unlink(missing_ok=True)
        train(cfg, resume=resume)
        return cfg.to_dict()

    # --- evaluation -----------------------------------------------------------------------
    def _policy(self, run: Run, d: Path) -> Any:
        from envsim.scenarios import make_config

        if run.method == "orca":
            return "orca"
        if run.method in BASELINES:
            from trainer.baselines.agent import load

            # the checkpoint's own look-ahead mode: the honest one (budgets.baseline_config)
            return load(d / f"{run.method}.pt", make_config("fapl", humans=run.humans))
        from trainer.train import BEST_AGENT, SACEvalPolicy, load_agent

        best = d / BEST_AGENT
        return SACEvalPolicy(load_agent(best if best.is_file() else d))

    def _evaluate(self, run: Run, policy: Any) -> Any:
        from envsim.evaluate import evaluate

        k = self.budget.test_episodes
        return evaluate(
            "fapl", policy, run.humans, k, first_case=TEST_FIRST_CASE, num_envs=min(64, k)
        )


def run_experiment(
    out: Path,
    budget: Budget,
    *,
    humans: tuple[int, ...] | None = None,
    seed: int = 0,
    command: str = "",
    say: Callable[[str], None] = print,
    api: Any = None,
    poll_s: float | None = None,
) -> dict[str, Any]:
    """Run (or resume) the experiment into ``out`` and write its report; returns the
    results (results.json's content). Raises :class:`ExperimentMismatch` when ``out``
    holds another budget or seed; KeyboardInterrupt passes through (finished runs and
    checkpoints stay).

    With ``api`` (a :class:`server.client.ApiClient` with an operator token) the runs are
    the service's jobs (:func:`trainer.experiment.jobs.run_remote`, polling every
    ``poll_s`` s, default its ``POLL_S``; a failed one raises :class:`trainer.experiment.jobs.RunFailed`), else
    they run here, one after the other."""
    import torch

    from fapl.machine import cpu_info
    from trainer.experiment.report import write_report

    humans = tuple(budget.humans if humans is None else humans)
    out = Path(out)
    meta = _check_same(out, budget, seed)
    # what the runs' jobs name, so that a worker knows it sees this experiment's DIR
    meta.setdefault("id", uuid.uuid4().hex)
    out.mkdir(parents=True, exist_ok=True)
    invocation = {
        "command": command,
        "date": _now(),
        "cpu": cpu_info(),
        "humans": list(humans),
        "code": code_version(),
    }
    if api is not None:
        invocation["service"] = api.base_url
    meta["invocations"].append(invocation)
    meta["budget"]["humans"] = sorted(set(meta["budget"]["humans"]) | set(humans))
    write_json(out / "experiment.json", meta)
    torch.set_num_threads(1)
    exp = Experiment(out, budget, humans, seed, say)
    say(
        f"experiment paper, budget {budget.name}, seed {seed}, humans "
        f"{','.join(map(str, humans))}: {len(exp.runs)} runs into {out}"
    )
    t0 = time.monotonic()
    try:
        if api is None:
            results = exp.run_all()
        else:
            from trainer.experiment.jobs import run_remote

            results = run_remote(api, exp, meta["id"], poll_s=poll_s)
    finally:
        invocation["wall_s"] = time.monotonic() - t0
        write_json(out / "experiment.json", meta)
    payload = write_report(out, budget, humans, seed, results, meta)
    say(f"report: {out / 'report.md'} (total {_hms(time.monotonic() - t0)})")
    return payload


def run_single(out: Path, budget: Budget, seed: int, run: Run, say: Callable) -> dict[str, Any]:
    """One run of the experiment in ``out`` (an ``experiment-run`` job's process): exactly
    what :func:`run_experiment` does for it, so both give the same results; returns its
    run.json's content."""
    import torch

    torch.set_num_threads(1)  # as run_experiment: the same arithmetic, bit for bit
    return Experiment(out, budget, (run.humans,), seed, say, runs=[run]).run_one(1, run)
