"""The reward interface: what the trainer asks of a reward, whichever kind it is.

The trainer has three kinds of reward -- the hand-crafted Eq. 1, the k-NN state entropy of
curious exploration (Eq. 6) and the reward learnt from preferences -- and two levels at
which a reward is passed around:

- :class:`RewardFn`, a *row* reward ``(obs (n, D), actions (n, A), next_obs (n, D),
  events: Events) -> rewards (n,) float32``, the function ``ReplayBuffer.relabel`` stores
  in bulk. Implemented by the hand-crafted reward over the stored events
  (:func:`trainer.buffers.handcrafted_reward`, :func:`~trainer.buffers.crowdnav_reward`)
  and by the learnt one (:meth:`trainer.reward_model.RewardEnsemble.as_reward_fn`,
  :func:`trainer.preference.learn.inputs_reward_fn`). The entropy reward is no row reward:
  a state's entropy depends on the other states of the buffer at the time of the update,
  so it is computed per minibatch and never stored.
- :class:`Reward`, a *training* reward: the object :func:`trainer.train.train` drives for
  the whole run -- it labels what it can once before training (:meth:`Reward.prepare`)
  and new rows as they arrive (:meth:`Reward.label`), draws the SAC minibatches with their
  rewards (:meth:`Reward.sample`) and is checkpointed. Implemented by
  :class:`trainer.hybrid.HandcraftedReward`, :class:`trainer.hybrid.EntropyReward` and
  :class:`trainer.preference.loop.PreferenceReward` (the learnt reward, with its preference
  rounds).

Both are :func:`typing.runtime_checkable` protocols: nothing subclasses them, and
``isinstance`` checks only that the members exist (tests/trainer/test_reward.py also
checks their signatures and calls each implementation).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:  # trainer.buffers imports this module
    from trainer.buffers import ReplayBatch, ReplayBuffer

__all__ = ["Events", "RewardFn", "Reward"]


class Events(NamedTuple):
    """Per-step events of a chunk of rows (numpy arrays, shape (n,)) handed to reward functions."""

    collision: np.ndarray  # bool
    goal: np.ndarray  # bool
    min_distance: np.ndarray  # float32, m
    terminated: np.ndarray  # bool
    truncated: np.ndarray  # bool
    source: np.ndarray  # int8 (trainer.buffers.Source)
    episode: np.ndarray  # int64
    step: np.ndarray  # int32


@runtime_checkable
class RewardFn(Protocol):
    """A row reward: ``n`` finite float32 rewards for ``n`` stored transitions."""

    def __call__(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, events: Events
    ) -> np.ndarray: ...


@runtime_checkable
class Reward(Protocol):
    """The training reward of a run (module docstring)."""

    #: ``TrainConfig.reward``: "handcrafted", "entropy" or "learnt".
    name: str

    def prepare(self, buffers: Sequence[ReplayBuffer]) -> None:
        """Label the rows stored before training (the demonstrations) where it labels."""
        ...

    def label(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, **events: np.ndarray
    ) -> np.ndarray | None:
        """Rewards (n,) float32 for ``n`` new rows (the buffer's event columns as keywords,
        named as :class:`Events`' fields), or None: stored without a reward."""
        ...

    def sample(
        self, buffers: Sequence[ReplayBuffer], batch_size: int, rng: np.random.Generator
    ) -> tuple[ReplayBatch, dict[str, float]]:
        """A SAC minibatch of ``batch_size`` rows of the union of ``buffers`` with this
        reward, and the charts to log beside the update's losses."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """What a checkpoint keeps of the reward (a resumed run continues bit for bit)."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None: ...
