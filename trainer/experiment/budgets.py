"""The experiment's budgets: how many episodes, labels and test cases each run gets.

A budget is a set of overrides on top of each method's own config
(:class:`trainer.baselines.train.BaselineConfig` for CADRL / SARL / RGL / RGL-MP,
:class:`trainer.config.TrainConfig` for APL / FAPL), plus the protocol's counts.

- ``full``: the paper's counts. Baselines as CrowdNav trains them (3,000 IL + 10,000 RL
  episodes); APL 10,000 episodes, FAPL 500 demonstrations + 3,000 curious-exploration
  episodes + 10,000 episodes, 1,500 synthetic-rater labels each; 500 test cases per crowd
  size; learning curves over 500-episode windows.
- ``small``: every count shrunk so that the whole experiment (5, 10 and 15 humans) should
  finish in under 2 hours on a 2-core machine (docs/experiment.md says how that was
  measured); :func:`shrunk` lists what differs from ``full``.
- ``tiny``: seconds per run, for the end-to-end test only; nothing learns.

What shrank is never written by hand: :func:`shrunk` compares each method's resolved
config with the ``full`` one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "BUDGETS",
    "Budget",
    "baseline_config",
    "train_config",
    "shrunk",
    "config_changes",
    "TEST_FIRST_CASE",
]

#: First test case of the protocol (``fapl`` case k = ``default_rng([2022, k])``): far from
#: the training runs' validation cases 0 .. eval_episodes - 1, never a training reset.
TEST_FIRST_CASE = 1000


@dataclass(frozen=True)
class Budget:
    """One budget: the protocol's counts and per-method config overrides."""

    name: str
    humans: tuple[int, ...]
    """Crowd sizes run when ``--humans`` is not given."""
    test_episodes: int
    """Unseen test cases per crowd size (the same ones for every method)."""
    curve_window: int
    """Episodes per point of the learning curves (the paper's Fig. 4: 500)."""
    baseline: Mapping[str, Any] = field(default_factory=dict)
    """BaselineConfig overrides for CADRL, SARL, RGL and RGL-MP (the same counts; RGL-MP
    plans at its own default depth and width, 2 and 2)."""
    apl: Mapping[str, Any] = field(default_factory=dict)
    """TrainConfig overrides for APL."""
    fapl: Mapping[str, Any] = field(default_factory=dict)
    """TrainConfig overrides for FAPL."""

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "humans": list(self.humans),
            "test_episodes": self.test_episodes,
            "curve_window": self.curve_window,
            "baseline": _jsonable(self.baseline),
            "apl": _jsonable(self.apl),
            "fapl": _jsonable(self.fapl),
        }


def _jsonable(d: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if hasattr(v, "to_dict"):
            v = v.to_dict()
        elif isinstance(v, tuple):
            v = list(v)
        elif isinstance(v, float) and math.isinf(v):
            v = "inf"
        out[k] = v
    return out


def _tiny_sac() -> Any:
    from trainer.sac import SACConfig

    return SACConfig(
        tau=0.02,
        init_alpha=1e-3,
        hidden_sizes=(32, 32),
        encoder_human_hidden=16,
        encoder_embed_dim=8,
        encoder_attention_hidden=8,
        encoder_robot_dim=8,
    )


# Settings every preference run shares whatever the budget: the synthetic rater labels.
_PREFERENCE = {"rater": "synthetic"}

# Display and bookkeeping for the in-process runs (not counts): progress lines, no TB.
_QUIET = {"tensorboard": False}

FULL = Budget(
    name="full",
    humans=(5, 10, 15),
    test_episodes=500,
    curve_window=500,
    baseline={},
    apl={**_PREFERENCE, **_QUIET, "labels": 1500},
    fapl={**_PREFERENCE, **_QUIET, "labels": 1500, "demos": 500},
)

# Sized in docs/experiment.md ("the small budget"): measured speeds on the 2-core machine.
# APL / FAPL keep the paper's 1,500 labels, asked in 6 rounds of 250 (bench/feedback.py's
# part 2 at small: FAPL's policy only succeeds at all from about 1,000 labels on; with the
# 150 labels of the first small report neither APL nor FAPL ever reached the goal).
_SMALL_PREF = {
    **_PREFERENCE,
    **_QUIET,
    "labels": 1500,
    "labels_per_round": 250,
    "round_every": 1200,
    "reward_hidden": 64,
    "reward_epochs": 20,
    "updates_per_step": 0.25,
    "eval_every": 25,
    "first_eval_at": 0,
    "eval_episodes": 50,
    "checkpoint_minutes": 2.0,
}


#: SAC at small, over TrainConfig's: 64-wide MLPs and a 32-wide encoder (also what
#: bench/feedback.py's part 2 trains at small).
SMALL_SAC_SIZES: dict[str, Any] = dict(
    hidden_sizes=(64, 64),
    encoder_human_hidden=32,
    encoder_embed_dim=32,
    encoder_attention_hidden=32,
    encoder_robot_dim=32,
)


def _small_sac() -> Any:
    """TrainConfig's SAC with :data:`SMALL_SAC_SIZES`."""
    import dataclasses

    from trainer.config import TrainConfig

    return dataclasses.replace(TrainConfig().sac, **SMALL_SAC_SIZES)


SMALL = Budget(
    name="small",
    humans=(5, 10, 15),
    test_episodes=100,
    curve_window=50,
    baseline={
        "il_episodes": 200,
        "il_epochs": 10,
        "rl_episodes": 150,
        "train_batches": 50,
        "epsilon_decay": 100,
        "target_update_interval": 25,
        "num_envs": 8,
    },
    # the first round at about 2,000 transitions for both (APL: learning_starts; FAPL: the
    # end of its exploration), then one every 1,200: the sixth at about 8,000
    apl={**_SMALL_PREF, "episodes": 110, "learning_starts": 2000},
    fapl={
        **_SMALL_PREF,
        "demos": 50,
        "exploration_episodes": 16,
        "temporary_episodes": 6,
        "episodes": 126,
        "learning_starts": 1000,
    },
)

_TINY_PREF = {
    **_PREFERENCE,
    **_QUIET,
    "num_envs": 2,
    "learning_starts": 40,
    "random_steps": 30,
    "batch_size": 16,
    "buffer_capacity": 2000,
    "updates_per_step": 0.1,
    "eval_every": 0,
    "checkpoint_every": 0,
    "checkpoint_minutes": 0.0,
    "log_every": 10,
    "progress": False,
    "labels": 10,
    "labels_per_round": 10,
    "round_every": 100,
    "segment_length": 8,
    "segment_pool": 20,
    "reward_members": 2,
    "reward_hidden": 16,
    "reward_epochs": 3,
    "heldout_segments": 0,
}
TINY = Budget(
    name="tiny",
    humans=(2,),
    test_episodes=3,
    curve_window=2,
    baseline={
        "il_episodes": 2,
        "il_epochs": 1,
        "rl_episodes": 2,
        "train_batches": 2,
        "epsilon_decay": 2,
        "target_update_interval": 1,
        "num_envs": 2,
    },
    apl={**_TINY_PREF, "episodes": 4},
    fapl={
        **_TINY_PREF,
        "demos": 1,
        "exploration_episodes": 2,
        "temporary_episodes": 1,
        "episodes": 4,
    },
)

#: The budgets by name (``--budget``).
BUDGETS: dict[str, Budget] = {b.name: b for b in (FULL, SMALL, TINY)}


def _with_sac(budget: Budget, overrides: Mapping[str, Any]) -> dict[str, Any]:
    kw = dict(overrides)
    if budget.name == "tiny":
        kw["sac"] = _tiny_sac()
    elif budget.name == "small":
        kw["sac"] = _small_sac()
    return kw


def baseline_config(budget: Budget, model: str, humans: int, seed: int) -> Any:
    """The :class:`BaselineConfig` of ``model`` in this budget: the paper's partial
    observation with the honest look-ahead (``query_env=False``: the robot propagates the
    humans it tracks; CrowdNav's query_env would read every human's true next state)."""
    from trainer.baselines.train import BaselineConfig

    return BaselineConfig(
        model=model, preset="fapl", humans=humans, seed=seed, query_env=False, **budget.baseline
    )


def train_config(budget: Budget, algo: str, humans: int, seed: int, out: str) -> Any:
    """The :class:`TrainConfig` of APL or FAPL (``algo``) in this budget, writing to ``out``."""
    from trainer.config import TrainConfig

    overrides = budget.apl if algo == "apl" else budget.fapl
    return TrainConfig(
        algo=algo, preset="fapl", humans=humans, seed=seed, out=out, **_with_sac(budget, overrides)
    )


def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, Mapping):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = list(v) if isinstance(v, tuple) else v
    return out


# Fields that say where and how a run is shown, not how much it computes.
_NOT_COUNTS = {"out", "progress", "progress_every", "tensorboard", "checkpoint_minutes"}


def config_changes(
    what: str, full: Mapping[str, Any], budget: Mapping[str, Any]
) -> list[dict[str, Any]]:
    """``[{"what": "<what> <field>", "full", "budget"}]`` for every field whose value differs
    between two configs' ``to_dict()`` (nested fields as ``sac.tau``), display and
    bookkeeping fields left out."""
    a, b = _flat(full), _flat(budget)
    return [
        {"what": f"{what} {k}", "full": a[k], "budget": b[k]}
        for k in a
        if a[k] != b[k] and k not in _NOT_COUNTS
    ]


def shrunk(budget: Budget, humans: int = 5, seed: int = 0) -> list[dict[str, Any]]:
    """What ``budget`` changes from ``full``: ``[{"what", "full", "budget"}]``, one row per
    protocol count and per method config field that differs (resolved configs compared)."""
    rows: list[dict[str, Any]] = []
    for name in ("test_episodes", "curve_window"):
        a, b = getattr(FULL, name), getattr(budget, name)
        if a != b:
            rows.append({"what": name, "full": a, "budget": b})
    if FULL.humans != budget.humans:
        rows.append(
            {"what": "humans (default)", "full": list(FULL.humans), "budget": list(budget.humans)}
        )
    rows += config_changes(
        "CADRL/SARL/RGL/RGL-MP",
        baseline_config(FULL, "sarl", humans, seed).to_dict(),
        baseline_config(budget, "sarl", humans, seed).to_dict(),
    )
    for algo in ("apl", "fapl"):
        rows += config_changes(
            algo.upper(),
            train_config(FULL, algo, humans, seed, "x").to_dict(),
            train_config(budget, algo, humans, seed, "x").to_dict(),
        )
    return rows
