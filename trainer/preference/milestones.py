"""The policy at label milestones: part 2 of the feedback-efficiency benchmark.

:func:`policy_at_milestones` trains one FAPL or APL run with
:attr:`trainer.config.TrainConfig.snapshot_labels` set to the milestones, so the run saves
the policy of each milestone as it passes it (the agent at the last step the run had used
at most M labels: just before the round that asks past M, or the end of the run for
M = ``labels``; :func:`trainer.train.snapshot_path`), then evaluates every snapshot's
deterministic policy on the same unseen test cases (:func:`envsim.evaluate.evaluate`;
``fapl`` case k = ``default_rng([2022, k])``, from
:data:`trainer.experiment.budgets.TEST_FIRST_CASE`: never a training reset, and apart from
the runs' own validation cases 0 .. ``eval_episodes`` - 1).

:func:`labels_ratio` is the paper's claim made measurable ("FAPL reaches APL's final
success rate with at most two-thirds of APL's labels").
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from trainer.config import TrainConfig

__all__ = ["labels_ratio", "policy_at_milestones", "evaluate_snapshots"]


def labels_ratio(
    labels: Sequence[int], fapl_success: Sequence[float], apl_success: Sequence[float]
) -> float | None:
    """The first milestone at which FAPL's (mean) success rate reaches APL's final one, over
    APL's final label count: ``min{labels[i] : fapl_success[i] >= apl_success[-1]} /
    labels[-1]``; None when FAPL never reaches it. The paper claims <= 2/3.

    ``labels`` are increasing milestones shared by both methods, the two success lists
    their success rates at those milestones (one value each, e.g. the mean over seeds)."""
    if not labels or len(fapl_success) != len(labels) or len(apl_success) != len(labels):
        raise ValueError(
            f"labels_ratio: one success rate per milestone for each method, got "
            f"{len(labels)} milestones, {len(fapl_success)} FAPL and {len(apl_success)} APL"
        )
    if any(a >= b for a, b in zip(labels, labels[1:], strict=False)):
        raise ValueError(f"labels_ratio: milestones must increase, got {list(labels)}")
    target = apl_success[-1]
    for m, s in zip(labels, fapl_success, strict=True):
        if s >= target:
            return m / labels[-1]
    return None


def evaluate_snapshots(
    out: str | Path,
    milestones: Sequence[int],
    humans: int,
    test_cases: int,
    first_case: int,
    preset: str = "fapl",
) -> list[dict[str, Any]]:
    """Evaluate each milestone's snapshot of the run in ``out`` on test cases
    ``first_case ..`` + ``test_cases``: one dict per milestone (``milestone``, ``labels``
    the snapshot's reward had, its ``episodes`` / ``global_step``, and the test metrics
    ``success_rate``, ``collision_rate``, ``timeout_rate``, ``discomfort_frequency``,
    ``mean_return``). A missing snapshot (the run never got there) raises ValueError."""
    import torch

    from envsim.evaluate import evaluate
    from trainer.train import SACEvalPolicy, load_agent, snapshot_path

    rows = []
    for m in milestones:
        path = snapshot_path(out, m)
        if not path.is_file():
            raise ValueError(
                f"no snapshot of milestone {m} in {out}: the run stopped before asking past "
                f"{m} labels (more episodes, or rounds closer together)"
            )
        saved = torch.load(path, map_location="cpu", weights_only=False)
        report = evaluate(
            preset,
            SACEvalPolicy(load_agent(path)),
            humans,
            test_cases,
            first_case=first_case,
            num_envs=min(128, test_cases),  # one pass (the results do not depend on it)
        )
        metrics = report.metrics
        rows.append(
            {
                "milestone": m,
                "labels": int(saved["labels"]),
                "episodes": int(saved["episodes"]),
                "global_step": int(saved["global_step"]),
                **{
                    k: float(metrics[k])
                    for k in (
                        "success_rate",
                        "collision_rate",
                        "timeout_rate",
                        "discomfort_frequency",
                        "mean_return",
                    )
                },
            }
        )
    return rows


def policy_at_milestones(
    cfg: TrainConfig,
    milestones: Sequence[int],
    test_cases: int,
    first_case: int,
    *,
    max_extensions: int = 4,
) -> dict[str, Any]:
    """Train ``cfg`` (FAPL or APL) saving the policy at each of ``milestones`` and evaluate
    the snapshots (module docstring): ``{"points": evaluate_snapshots(...), "summary":
    the run's summary.json, "episodes_added": ...}``.

    The rounds are spaced in transitions, the run's length in episodes: when the episodes
    end before the rounds have asked every label (short episodes), the run is resumed --
    the same run, bit for bit, only longer -- with a quarter more of ``cfg.episodes`` at a
    time, at most ``max_extensions`` times; ``episodes_added`` says how many it took."""
    from trainer.train import train

    cfg = cfg.replace(snapshot_labels=tuple(milestones))
    train(cfg)
    summary = json.loads((Path(cfg.out) / "summary.json").read_text())
    added = 0
    step = max(1, cfg.episodes // 4)
    for _ in range(max_extensions):
        if summary["preference"]["labels_used"] >= cfg.labels:
            break
        added += step
        train(cfg.replace(episodes=cfg.episodes + added), resume=True)
        summary = json.loads((Path(cfg.out) / "summary.json").read_text())
    points = evaluate_snapshots(cfg.out, milestones, cfg.humans, test_cases, first_case, cfg.preset)
    return {"points": points, "summary": summary, "episodes_added": added}
