"""Replay buffers EB and B (paper Sec. III-B, Algorithms 1-2) with relabelable rewards.

A :class:`ReplayBuffer` preallocates numpy columns for ``capacity`` transitions:

    column         dtype    shape      meaning
    obs            float32  (C, D)     s_t, flat (layout: trainer.obs.ObsSpec)
    actions        float32  (C, A)     a_t, (vx, vy) in m/s as the policy/expert issued it
    next_obs       float32  (C, D)     s_{t+1} (the episode's last observation on its last step)
    rewards        float32  (C,)       r_t under the *current* reward function; NaN until labelled
    has_reward     bool     (C,)       the row has been labelled (expert rows start without one)
    terminated     bool     (C,)       the episode ended in a terminal state (collision or goal)
    truncated      bool     (C,)       the episode was cut by the time limit (bootstraps)
    collision      bool     (C,)       events of the step, kept so any reward can be recomputed
    goal           bool     (C,)
    min_distance   float32  (C,)       closest robot-human surface distance over the step (m; inf: none)
    source         int8     (C,)       :class:`Source`: expert / exploration / temporary / policy
    episode        int64    (C,)       episode id (unique within a run, chosen by the caller)
    step           int32    (C,)       index of the step within its episode

Expert demonstrations are stored without a reward (the paper stores (s, a_expert, s')),
:meth:`ReplayBuffer.relabel` recomputes the reward column of every row in bulk whenever the
reward function changes, :meth:`ReplayBuffer.sample` refuses unlabelled rows, and
:meth:`ReplayBuffer.move_into` implements "EB <- EB U B" (Algorithm 2). Terminations are kept
apart from truncations so that time-outs bootstrap. When a buffer is full the oldest rows are
overwritten (ring), like Stable-Baselines3's buffers; size EB for the whole run to keep all.

A reward function (:class:`trainer.reward.RewardFn`) maps numpy chunks ``(obs (n, D), actions
(n, A), next_obs (n, D), events: Events) -> rewards (n,)``; :func:`handcrafted_reward` builds the
paper's Eq. 1 over the stored events with a scenario config's constants (its discomfort
distance, penalties; envsim keeps the rules), so expert rows can be labelled by it too.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch

from envsim.events import reward_of_events
from envsim.scenarios import CrowdNavConfig, FaplConfig
from trainer.reward import Events, RewardFn

__all__ = [
    "Source",
    "ReplayBatch",
    "ReplayBuffer",
    "sample_union",
    "handcrafted_reward",
    "crowdnav_reward",
    "preset_reward",
    "REWARD_FUNCTIONS",
    "reward_function",
]


class Source(enum.IntEnum):
    """Where a transition came from (the paper's experience kinds, plus later policy rollouts)."""

    EXPERT = 0  # demonstrations (scripted expert or human tele-op): (s, a_expert, s')
    EXPLORATION = 1  # curious exploration stored in EB
    TEMPORARY = 2  # early exploration stored in B ("incoherent samples")
    POLICY = 3  # rollouts of the policy being trained (Algorithm 3)


class ReplayBatch(NamedTuple):
    """A sampled minibatch as torch tensors (float32 unless noted)."""

    obs: torch.Tensor  # (B, D)
    actions: torch.Tensor  # (B, A)
    next_obs: torch.Tensor  # (B, D)
    rewards: torch.Tensor  # (B,)
    terminations: torch.Tensor  # (B,) 0/1: no bootstrap
    truncations: torch.Tensor  # (B,) 0/1: time-out (still bootstraps)


_EVENT_COLUMNS = (
    "collision",
    "goal",
    "min_distance",
    "terminated",
    "truncated",
    "source",
    "episode",
    "step",
)
_COLUMNS = ("obs", "actions", "next_obs", "rewards", "has_reward", *_EVENT_COLUMNS)


def _positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


class ReplayBuffer:
    """Preallocated transition store (see the module docstring for the columns).

    Args:
        capacity: number of transitions C.
        obs_dim: flat observation length D.
        action_dim: action length A.
        name: shown in error messages ("EB", "B").
    """

    def __init__(
        self, capacity: int, obs_dim: int, action_dim: int = 2, name: str = "buffer"
    ) -> None:
        self.capacity = _positive_int("capacity", capacity)
        self.obs_dim = _positive_int("obs_dim", obs_dim)
        self.action_dim = _positive_int("action_dim", action_dim)
        self.name = name
        c = self.capacity
        self.obs = np.zeros((c, self.obs_dim), np.float32)
        self.actions = np.zeros((c, self.action_dim), np.float32)
        self.next_obs = np.zeros((c, self.obs_dim), np.float32)
        self.rewards = np.full(c, np.nan, np.float32)
        self.has_reward = np.zeros(c, bool)
        self.terminated = np.zeros(c, bool)
        self.truncated = np.zeros(c, bool)
        self.collision = np.zeros(c, bool)
        self.goal = np.zeros(c, bool)
        self.min_distance = np.full(c, np.inf, np.float32)
        self.source = np.zeros(c, np.int8)
        self.episode = np.zeros(c, np.int64)
        self.step = np.zeros(c, np.int32)
        self.pos = 0  # next row to write
        self.full = False

    def __len__(self) -> int:
        return self.capacity if self.full else self.pos

    def __repr__(self) -> str:
        return f"ReplayBuffer(name={self.name!r}, size={len(self)}, capacity={self.capacity})"

    # ------------------------------------------------------------------------- writing
    def add(
        self,
        obs: np.ndarray,
        actions: np.ndarray,
        next_obs: np.ndarray,
        *,
        terminated: Any,
        truncated: Any,
        collision: Any,
        goal: Any,
        min_distance: Any,
        source: Source | int | Any,
        episode: Any,
        step: Any,
        rewards: Any = None,
    ) -> None:
        """Append n transitions (arrays with a leading n; scalars broadcast).

        ``rewards=None`` stores them unlabelled (``has_reward`` False, reward NaN) as the
        paper stores expert triples; otherwise the given rewards (n,) are stored as labelled.
        """
        obs = np.asarray(obs, np.float32)
        if obs.ndim == 1:
            obs = obs[None]
        n = obs.shape[0]
        actions = np.asarray(actions, np.float32)
        next_obs = np.asarray(next_obs, np.float32)
        if actions.ndim == 1:
            actions = actions[None]
        if next_obs.ndim == 1:
            next_obs = next_obs[None]
        if obs.shape != (n, self.obs_dim) or next_obs.shape != (n, self.obs_dim):
            raise ValueError(
                f"{self.name}: obs and next_obs must be (n, {self.obs_dim}), got {obs.shape} and {next_obs.shape}"
            )
        if actions.shape != (n, self.action_dim):
            raise ValueError(
                f"{self.name}: actions must be (n, {self.action_dim}), got {actions.shape}"
            )
        for label, arr in (("obs", obs), ("actions", actions), ("next_obs", next_obs)):
            if not np.isfinite(arr).all():
                raise ValueError(f"{self.name}: {label} contains NaN or inf")
        if n > self.capacity:
            raise ValueError(
                f"{self.name}: cannot add {n} rows to a buffer of capacity {self.capacity}"
            )

        def col(label: str, value: Any, dtype: Any) -> np.ndarray:
            arr = np.broadcast_to(np.asarray(value), (n,))
            if dtype is bool and arr.dtype != bool and not np.isin(arr, (0, 1)).all():
                raise ValueError(f"{self.name}: {label} must be boolean, got {arr!r}")
            return arr.astype(dtype, copy=False)

        values = {
            "terminated": col("terminated", terminated, bool),
            "truncated": col("truncated", truncated, bool),
            "collision": col("collision", collision, bool),
            "goal": col("goal", goal, bool),
            "min_distance": col("min_distance", min_distance, np.float32),
            "source": col("source", source, np.int8),
            "episode": col("episode", episode, np.int64),
            "step": col("step", step, np.int32),
        }
        if np.isnan(values["min_distance"]).any():
            raise ValueError(f"{self.name}: min_distance contains NaN (use inf for 'no human')")
        valid_sources = [int(s) for s in Source]
        if not np.isin(values["source"], valid_sources).all():
            raise ValueError(
                f"{self.name}: source must be one of {valid_sources}, got {values['source']!r}"
            )
        if rewards is None:
            reward_col = np.full(n, np.nan, np.float32)
            labelled = False
        else:
            reward_col = np.broadcast_to(np.asarray(rewards, np.float32), (n,))
            if not np.isfinite(reward_col).all():
                raise ValueError(f"{self.name}: rewards contain NaN or inf")
            labelled = True

        idx = (self.pos + np.arange(n)) % self.capacity
        self.obs[idx] = obs
        self.actions[idx] = actions
        self.next_obs[idx] = next_obs
        self.rewards[idx] = reward_col
        self.has_reward[idx] = labelled
        for label, arr in values.items():
            getattr(self, label)[idx] = arr
        if self.pos + n >= self.capacity:
            self.full = True
        self.pos = (self.pos + n) % self.capacity

    def clear(self) -> None:
        """Forget every row (the arrays stay allocated)."""
        self.pos = 0
        self.full = False
        self.rewards.fill(np.nan)
        self.has_reward.fill(False)

    # -------------------------------------------------------------------------- views
    def _order(self) -> np.ndarray | slice:
        """Rows oldest first: a slice when not wrapped, else an index array."""
        if not self.full:
            return slice(0, self.pos)
        if self.pos == 0:
            return slice(0, self.capacity)
        return np.concatenate([np.arange(self.pos, self.capacity), np.arange(self.pos)])

    def events(self, rows: slice | np.ndarray) -> Events:
        """The event columns of ``rows`` (a slice or index array) as :class:`Events`."""
        return Events(*(getattr(self, c)[rows] for c in _EVENT_COLUMNS))

    @property
    def num_unlabelled(self) -> int:
        """Rows stored without a reward (e.g. expert demonstrations before any labelling)."""
        return int(len(self) - self.has_reward[: len(self)].sum())

    # ------------------------------------------------------------------------ relabel
    def relabel(self, reward_fn: RewardFn, batch_size: int = 65536) -> int:
        """Recompute the reward of every stored row with ``reward_fn``, ``batch_size`` rows at a time.

        Chunks are contiguous row ranges (numpy views, no copies). Returns the number of
        rows labelled. ``reward_fn`` must return ``n`` finite rewards for ``n`` rows.
        """
        batch_size = _positive_int("batch_size", batch_size)
        size = len(self)
        for start in range(0, size, batch_size):
            rows = slice(start, min(start + batch_size, size))
            n = rows.stop - rows.start
            out = np.asarray(
                reward_fn(
                    self.obs[rows], self.actions[rows], self.next_obs[rows], self.events(rows)
                ),
                dtype=np.float32,
            )
            if out.shape != (n,):
                raise ValueError(
                    f"{self.name}: reward_fn returned shape {out.shape} for {n} rows, expected ({n},)"
                )
            if not np.isfinite(out).all():
                raise ValueError(
                    f"{self.name}: reward_fn returned NaN or inf (rows {rows.start}-{rows.stop - 1})"
                )
            self.rewards[rows] = out
            self.has_reward[rows] = True
        return size

    # ------------------------------------------------------------------------- sample
    def _gather(self, idx: np.ndarray, device: torch.device | str) -> ReplayBatch:
        if not self.has_reward[idx].all():
            missing = int((~self.has_reward[idx]).sum())
            raise ValueError(
                f"{self.name}: {missing} sampled rows have no reward; relabel() the buffer first"
            )
        return _to_batch(
            self.obs[idx],
            self.actions[idx],
            self.next_obs[idx],
            self.rewards[idx],
            self.terminated[idx],
            self.truncated[idx],
            device,
        )

    def sample(
        self, batch_size: int, rng: np.random.Generator, device: torch.device | str = "cpu"
    ) -> ReplayBatch:
        """``batch_size`` rows drawn uniformly with replacement using ``rng``."""
        batch_size = _positive_int("batch_size", batch_size)
        if len(self) == 0:
            raise ValueError(f"{self.name}: cannot sample from an empty buffer")
        return self._gather(rng.integers(0, len(self), size=batch_size), device)

    # --------------------------------------------------------------------------- move
    def move_into(self, other: ReplayBuffer) -> int:
        """Append every row of this buffer to ``other`` (oldest first) and clear this one.

        Algorithm 2's "EB <- EB U B". Labels (and their absence) move with the rows.
        Returns the number of rows moved.
        """
        if other is self:
            raise ValueError(f"{self.name}: cannot move a buffer into itself")
        if (other.obs_dim, other.action_dim) != (self.obs_dim, self.action_dim):
            raise ValueError(
                f"cannot move {self.name} (obs {self.obs_dim}, action {self.action_dim}) into "
                f"{other.name} (obs {other.obs_dim}, action {other.action_dim})"
            )
        n = len(self)
        if n > other.capacity:
            raise ValueError(
                f"{other.name} (capacity {other.capacity}) cannot hold {n} rows of {self.name}"
            )
        order = self._order()
        idx = (other.pos + np.arange(n)) % other.capacity
        for c in _COLUMNS:
            getattr(other, c)[idx] = getattr(self, c)[order]
        if other.pos + n >= other.capacity:
            other.full = True
        other.pos = (other.pos + n) % other.capacity
        self.clear()
        return n

    # -------------------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, Any]:
        """The stored rows in their physical layout (copies), ``pos``, ``full`` and the shape.

        Rows are saved as stored, not oldest first: :meth:`sample` (and every caller that
        draws row indices, e.g. the entropy reward) indexes physical rows, so a restored
        buffer must put each row back where it was for the same generator to draw the same
        transitions after a wrap.
        """
        n = len(self)
        state: dict[str, Any] = {c: getattr(self, c)[:n].copy() for c in _COLUMNS}
        state.update(
            capacity=self.capacity,
            obs_dim=self.obs_dim,
            action_dim=self.action_dim,
            name=self.name,
            pos=self.pos,
            full=self.full,
        )
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict` output into this (same-shaped) buffer.

        A state without ``pos`` (checkpoints of format 1 written before the layout was kept)
        holds its rows oldest first; they are restored from row 0, which keeps every row
        but not a wrapped buffer's physical order.
        """
        shape = (int(state["capacity"]), int(state["obs_dim"]), int(state["action_dim"]))
        if shape != (self.capacity, self.obs_dim, self.action_dim):
            raise ValueError(
                f"{self.name}: state has (capacity, obs_dim, action_dim) {shape}, buffer has "
                f"{(self.capacity, self.obs_dim, self.action_dim)}"
            )
        n = len(state["obs"])
        if state.get("full", False):  # rows as stored; the next write goes to row pos
            pos, full = int(state["pos"]), True
            consistent = n == self.capacity and 0 <= pos < self.capacity
        else:  # rows 0..n-1 oldest first (as is every old-format state): as n adds would
            consistent = int(state.get("pos", n)) == n
            pos, full = n % self.capacity, n == self.capacity
        if not consistent:
            raise ValueError(
                f"{self.name}: inconsistent state: {n} rows with pos={state.get('pos')}, "
                f"full={state.get('full')} in a buffer of capacity {self.capacity}"
            )
        self.clear()
        for c in _COLUMNS:
            getattr(self, c)[:n] = state[c]
        self.pos = pos
        self.full = full


def _to_batch(obs, actions, next_obs, rewards, terminated, truncated, device) -> ReplayBatch:
    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a)).to(device)

    return ReplayBatch(
        t(obs),
        t(actions),
        t(next_obs),
        t(rewards),
        t(terminated.astype(np.float32)),
        t(truncated.astype(np.float32)),
    )


def sample_union(
    buffers: Sequence[ReplayBuffer],
    batch_size: int,
    rng: np.random.Generator,
    device: torch.device | str = "cpu",
) -> ReplayBatch:
    """Sample uniformly from the union of ``buffers`` (e.g. EB and B) as if they were one.

    Each row of every buffer is equally likely, so a buffer contributes in proportion to its
    size. The batch keeps the draw order.
    """
    batch_size = _positive_int("batch_size", batch_size)
    if not buffers:
        raise ValueError("sample_union needs at least one buffer")
    sizes = np.array([len(b) for b in buffers])
    total = int(sizes.sum())
    if total == 0:
        raise ValueError(f"cannot sample from empty buffers {[b.name for b in buffers]}")
    dims = {(b.obs_dim, b.action_dim) for b in buffers}
    if len(dims) != 1:
        raise ValueError(f"buffers have different (obs_dim, action_dim): {sorted(dims)}")
    draw = rng.integers(0, total, size=batch_size)
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    which = np.searchsorted(offsets, draw, side="right") - 1
    obs_dim, action_dim = dims.pop()
    obs = np.empty((batch_size, obs_dim), np.float32)
    next_obs = np.empty((batch_size, obs_dim), np.float32)
    actions = np.empty((batch_size, action_dim), np.float32)
    rewards = np.empty(batch_size, np.float32)
    terminated = np.empty(batch_size, bool)
    truncated = np.empty(batch_size, bool)
    for i, buf in enumerate(buffers):
        sel = np.flatnonzero(which == i)
        if sel.size == 0:
            continue
        local = draw[sel] - offsets[i]
        if not buf.has_reward[local].all():
            raise ValueError(f"{buf.name}: sampled rows have no reward; relabel() the buffer first")
        obs[sel] = buf.obs[local]
        next_obs[sel] = buf.next_obs[local]
        actions[sel] = buf.actions[local]
        rewards[sel] = buf.rewards[local]
        terminated[sel] = buf.terminated[local]
        truncated[sel] = buf.truncated[local]
    return _to_batch(obs, actions, next_obs, rewards, terminated, truncated, device)


# ----------------------------------------------------------------------------- rewards
def handcrafted_reward(env_config: FaplConfig | CrowdNavConfig) -> RewardFn:
    """The paper's Eq. 1 over the stored events with ``env_config``'s constants, as a
    :class:`~trainer.reward.RewardFn` giving (n,) float32 (the ``fapl`` preset's reward).

    ``collision_penalty`` (-0.25) on collision; else ``(d - discomfort_dist) *
    discomfort_penalty_factor`` (``-0.1 + d/2`` with the defaults) if the closest surface
    distance d over the step is below ``discomfort_dist`` (0.2 m); else ``success_reward``
    (+1) on reaching the goal; else 0 (the order of Eq. 1). Computed in float64 as the env
    does (:func:`envsim.events.reward_of_events`).
    """
    return _EventReward(env_config, "fapl")


def crowdnav_reward(env_config: FaplConfig | CrowdNavConfig) -> RewardFn:
    """vita-epfl/CrowdNav's reward (the ``crowdnav`` preset's) over the stored events with
    ``env_config``'s constants, as a :class:`~trainer.reward.RewardFn` giving (n,) float32.

    Time-out 0 (even with a collision on that step); else collision ``collision_penalty``;
    else goal ``success_reward``; else ``(d - discomfort_dist) * discomfort_penalty_factor *
    time_step`` if d < ``discomfort_dist``; else 0.
    """
    return _EventReward(env_config, "crowdnav")


def preset_reward(env_config: FaplConfig | CrowdNavConfig) -> RewardFn:
    """The reward the env itself gives on ``env_config``'s preset, over the stored events:
    :func:`handcrafted_reward` (Eq. 1) on ``fapl``, :func:`crowdnav_reward` on ``crowdnav``
    (what ``--reward handcrafted`` trains on, so its labels add up to the env's returns and
    a CrowdNav-preset run is trained on CrowdNav's reward, as its baselines are)."""
    return _EventReward(env_config, env_config.preset)


class _EventReward:
    """A preset's step reward over stored events (:func:`envsim.events.reward_of_events`)."""

    def __init__(self, env_config: FaplConfig | CrowdNavConfig, rules: str) -> None:
        self.env_config = env_config
        self.rules = rules

    def __call__(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, events: Events
    ) -> np.ndarray:
        r = reward_of_events(
            self.env_config,
            events.collision,
            events.goal,
            events.truncated,
            events.min_distance,
            rules=self.rules,
        )
        return r.astype(np.float32)


REWARD_FUNCTIONS: dict[str, Callable[[FaplConfig | CrowdNavConfig], RewardFn]] = {
    "handcrafted": handcrafted_reward,
    "crowdnav": crowdnav_reward,
}
"""Event-based reward functions by name, each built from a scenario config (the learnt
reward model plugs in as a callable)."""


def reward_function(name: str, env_config: FaplConfig | CrowdNavConfig) -> RewardFn:
    """The reward function ``name`` with ``env_config``'s constants; an unknown name raises
    ValueError listing the known ones."""
    try:
        make = REWARD_FUNCTIONS[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"reward: unknown reward {name!r}; expected one of {sorted(REWARD_FUNCTIONS)}"
        ) from None
    return make(env_config)
