"""Demonstrations for the trainer: the loader into (s, a, s') rows.

The demonstration format itself (:class:`Demonstration`, :class:`FinalState`, the JSONL form,
building records from a vector env's state) lives in :mod:`envsim.demonstration`, where the
web tele-op that records demonstrations can use it too; demonstrations in the segment store
are read by :mod:`server.store.demos`. Both are re-exported here, so ``trainer.demos`` keeps
its public names.

Transitions. :func:`to_transitions` turns demonstrations into the replay buffers' rows:
``s_t`` is the env's observation computed from record t by :func:`envsim.env.observation`
(re-exported here) -- exactly
what ``CrowdEnv`` would have returned (same float64 values rounded to float32, same field
of view flags, zeros for unseen humans; a test checks it against the env), ``a_t`` the
record's action (m/s), ``s_{t+1}`` the observation of record t+1 (or of the final state),
``terminated`` = collision or goal, ``truncated`` = time-out, plus the step's events so any
reward can be computed later. Rewards are *not* taken from the records: the paper stores
expert triples without a reward (``has_reward`` False) and the reward function labels them.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from envsim.demonstration import (
    Demonstration,
    FinalState,
    final_state_of,
    read_jsonl,
    records_of_step,
    write_jsonl,
)
from envsim.env import observation
from envsim.record import HumansState, RobotState
from server.store.demos import read_store

__all__ = [
    "FinalState",
    "Demonstration",
    "Transitions",
    "observation",
    "records_of_step",
    "final_state_of",
    "to_transitions",
    "write_jsonl",
    "read_jsonl",
    "read_store",
    "load_demonstrations",
]


# ----------------------------------------------------------------------- transitions
class Transitions(NamedTuple):
    """Replay rows of demonstrations (numpy, leading axis n = number of transitions)."""

    obs: np.ndarray  # (n, D) float32, flat (trainer.obs.ObsSpec layout)
    actions: np.ndarray  # (n, 2) float32, m/s
    next_obs: np.ndarray  # (n, D) float32
    terminated: np.ndarray  # (n,) bool: collision or goal
    truncated: np.ndarray  # (n,) bool: time-out
    collision: np.ndarray  # (n,) bool
    goal: np.ndarray  # (n,) bool
    min_distance: np.ndarray  # (n,) float32, m (inf: no humans)
    episode: np.ndarray  # (n,) int64, index of the demonstration in the input sequence
    step: np.ndarray  # (n,) int32, step index within its episode

    def __len__(self) -> int:  # type: ignore[override]
        return int(self.obs.shape[0])


def _flat(spec: Any, robot: RobotState, humans: HumansState) -> np.ndarray:
    return spec.flatten(observation(robot, humans))


def to_transitions(demos: Sequence[Demonstration], spec: Any) -> Transitions:
    """(s, a, s') rows of ``demos`` for the layout ``spec`` (:class:`trainer.obs.ObsSpec`).

    Raises ValueError when a demonstration's human count differs from ``spec.num_humans``.
    The rule for the last step of each demonstration is in the module docstring.
    """
    cols: dict[str, list] = {k: [] for k in Transitions._fields}
    for d_idx, demo in enumerate(demos):
        if demo.humans != spec.num_humans:
            raise ValueError(
                f"demonstration {d_idx} (run {demo.run!r}, episode {demo.episode}) has "
                f"{demo.humans} humans; the env being trained has {spec.num_humans}"
            )
        states = [_flat(spec, rec.robot, rec.humans) for rec in demo.steps]
        if demo.final is not None:
            states.append(_flat(spec, demo.final.robot, demo.final.humans))
        for t, rec in enumerate(demo.steps):
            ev = rec.events
            terminated = ev.collision or ev.goal
            if t + 1 < len(states):
                nxt = states[t + 1]
            elif terminated:
                nxt = states[t]  # no bootstrap through a terminal step: s' is never used
            else:
                break  # a cut recording: the last step has no s'
            cols["obs"].append(states[t])
            cols["actions"].append(np.asarray(rec.action, dtype=np.float32))
            cols["next_obs"].append(nxt)
            cols["terminated"].append(terminated)
            cols["truncated"].append(ev.timeout and not terminated)
            cols["collision"].append(ev.collision)
            cols["goal"].append(ev.goal)
            cols["min_distance"].append(ev.min_distance)
            cols["episode"].append(d_idx)
            cols["step"].append(rec.step)
            if terminated:
                break  # nothing after a terminal step belongs to the episode
    d = spec.dim
    return Transitions(
        obs=np.asarray(cols["obs"], dtype=np.float32).reshape(-1, d),
        actions=np.asarray(cols["actions"], dtype=np.float32).reshape(-1, 2),
        next_obs=np.asarray(cols["next_obs"], dtype=np.float32).reshape(-1, d),
        terminated=np.asarray(cols["terminated"], dtype=bool),
        truncated=np.asarray(cols["truncated"], dtype=bool),
        collision=np.asarray(cols["collision"], dtype=bool),
        goal=np.asarray(cols["goal"], dtype=bool),
        min_distance=np.asarray(cols["min_distance"], dtype=np.float32),
        episode=np.asarray(cols["episode"], dtype=np.int64),
        step=np.asarray(cols["step"], dtype=np.int32),
    )


def load_demonstrations(
    source: str | os.PathLike[str], *, preset: str = "fapl", limit: int | None = None
) -> list[Demonstration]:
    """Demonstrations from ``source``: a segment-store directory (it holds ``*.mcap`` files;
    :func:`read_store`), a JSONL file, or a directory of ``*.jsonl`` files (sorted by name).
    At most ``limit`` are returned (all when None), in that order.

    Raises ValueError when ``source`` does not exist or holds no demonstration.
    """
    p = Path(source)
    if p.is_dir() and any(p.glob("*.mcap")):
        out = read_store(p, preset=preset)
        if not out:
            raise ValueError(f"segment store {str(p)!r} holds no expert segment")
        return out if limit is None else out[:limit]
    if p.is_dir():
        files = sorted(p.glob("*.jsonl"))
        if not files:
            raise ValueError(f"demonstrations directory {str(p)!r} holds no *.jsonl file")
    elif p.is_file():
        files = [p]
    else:
        raise ValueError(f"demonstrations source {str(p)!r} does not exist")
    out: list[Demonstration] = []
    for f in files:
        out.extend(read_jsonl(f, preset=preset))
        if limit is not None and len(out) >= limit:
            return out[:limit]
    if not out:
        raise ValueError(f"no demonstrations found in {str(p)!r}")
    return out
