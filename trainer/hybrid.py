"""Hybrid experience learning (the paper's Algorithm 1), as parts the training loop uses.

Algorithm 1 has two phases, both served by :func:`trainer.train.train`:

1. **Expert demonstration**: demonstrations (scripted expert, :mod:`trainer.expert`, or
   recorded ones, :mod:`trainer.demos`) go into EB as ``(s_t, a_expert, s_{t+1})`` *without*
   a reward (``has_reward`` False): :func:`demonstrations_for` gets them,
   :func:`store_demonstrations` writes them.
2. **Curious exploration**: SAC is trained on the k-NN state-entropy reward (Eq. 6) for
   ``exploration_episodes`` episodes (the paper: 3,000); the transitions of the first
   ``temporary_episodes`` (1,000) go into the temporary buffer B, the rest into EB
   (:func:`destination`). Minibatches are drawn from EB U B (:class:`EntropyReward`).

Reading of the paper where it is ambiguous (documented in docs/trainer.md):

- Algorithm 1 says "sample minibatch transitions ~ B", but stops filling B after
  ``t_memory``; sampling from B alone would freeze the training data after the first
  1,000 episodes. Minibatches here are uniform over EB U B (demonstrations included: the
  entropy reward is a function of the state only, so expert states get one like any
  other).
- The exploration reward of Eq. 6 is evaluated for ``s_{t+1}``, the state the action led
  to (Algorithm 1: "take a_t, reach s_{t+1}, compute r_t"): a reward for the state s_t the
  action started from could not be influenced by the action. It is recomputed for every
  sampled minibatch against the buffer's current states (so it is never stale) and never
  stored: the buffers keep exploration rows unlabelled, as the paper stores EB's
  ``(s_t, a_exploration, s_{t+1})`` triples, until a reward function labels them.

With ``reward="handcrafted"`` (the env's own reward: Eq. 1 on ``fapl``, CrowdNav's on
``crowdnav``) the same parts are used for a plain SAC run seeded with demonstrations: every
row -- demonstrations included -- is labelled by :func:`trainer.buffers.preset_reward`
from its stored events
(:class:`HandcraftedReward`), and every online episode goes to EB (source "policy").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from envsim.scenarios import CrowdNavConfig, FaplConfig, make_config
from trainer.buffers import (
    ReplayBatch,
    ReplayBuffer,
    Source,
    preset_reward,
    sample_union,
)
from trainer.demos import Demonstration, load_demonstrations, to_transitions
from trainer.entropy import EntropyConfig, StateEntropyReward
from trainer.obs import ObsSpec
from trainer.reward import Events

if TYPE_CHECKING:
    from trainer.config import TrainConfig

__all__ = [
    "Destination",
    "destination",
    "demonstrations_for",
    "store_demonstrations",
    "HandcraftedReward",
    "EntropyReward",
    "make_reward",
]


@dataclass(frozen=True)
class Destination:
    """Where an online episode's transitions go: buffer "EB" or "B", with their source."""

    buffer: str
    source: Source


def destination(reward: str, online_episode: int, temporary_episodes: int) -> Destination:
    """The buffer of online episode ``online_episode`` (0-based, in the order episodes start).

    Curious exploration (``reward="entropy"``): the first ``temporary_episodes`` go to B as
    temporary experience, the rest to EB as exploration experience. Otherwise: EB, policy.
    """
    if reward == "entropy":
        if online_episode < temporary_episodes:
            return Destination("B", Source.TEMPORARY)
        return Destination("EB", Source.EXPLORATION)
    return Destination("EB", Source.POLICY)


def demonstrations_for(cfg: TrainConfig, seed: int) -> list[Demonstration]:
    """The demonstrations a run starts with (``cfg``: the run's config).

    ``demos_from`` set: recorded demonstrations loaded from there (at most ``demos`` of
    them when ``demos`` > 0); else ``demos`` scripted-expert episodes generated with
    ``seed``; else none. Raises ValueError when recorded ones do not match the run's preset
    or human count.
    """
    if cfg.demos_from is not None:
        demos = load_demonstrations(cfg.demos_from, preset=cfg.preset, limit=cfg.demos or None)
        for d in demos:
            if d.preset != cfg.preset or d.humans != cfg.humans:
                raise ValueError(
                    f"TrainConfig.demos_from: demonstration (run {d.run!r}, episode {d.episode}) "
                    f"was recorded in preset {d.preset!r} with {d.humans} humans; this run trains "
                    f"{cfg.preset!r} with {cfg.humans}"
                )
        return demos
    if cfg.demos == 0:
        return []
    from trainer.expert import generate_demonstrations

    return generate_demonstrations(
        cfg.demos,
        preset=cfg.preset,
        humans=cfg.humans,
        seed=seed,
        config=cfg.expert,
        num_envs=min(cfg.num_envs * 2, 32),
    )


def store_demonstrations(
    eb: ReplayBuffer, demos: Sequence[Demonstration], spec: ObsSpec, first_episode: int = 0
) -> int:
    """Append the (s, a_expert, s') rows of ``demos`` to ``eb`` without rewards.

    Episode ids are ``first_episode + index in demos``. Returns the number of rows.
    """
    tr = to_transitions(demos, spec)
    if len(tr) == 0:
        return 0
    if len(tr) > eb.capacity:
        raise ValueError(
            f"TrainConfig.buffer_capacity ({eb.capacity}) cannot hold the {len(tr)} "
            f"demonstration transitions"
        )
    eb.add(
        tr.obs,
        tr.actions,
        tr.next_obs,
        terminated=tr.terminated,
        truncated=tr.truncated,
        collision=tr.collision,
        goal=tr.goal,
        min_distance=tr.min_distance,
        source=Source.EXPERT,
        episode=first_episode + tr.episode,
        step=tr.step,
        rewards=None,
    )
    return len(tr)


def _events(collision, goal, min_distance, terminated, truncated, source, episode, step) -> Events:
    n = len(collision)
    return Events(
        np.asarray(collision, bool),
        np.asarray(goal, bool),
        np.asarray(min_distance, np.float32),
        np.asarray(terminated, bool),
        np.asarray(truncated, bool),
        np.broadcast_to(np.asarray(source, np.int8), (n,)),
        np.broadcast_to(np.asarray(episode, np.int64), (n,)),
        np.broadcast_to(np.asarray(step, np.int32), (n,)),
    )


class HandcraftedReward:
    """The env's own reward as a training reward (:class:`trainer.reward.Reward`): every row's
    reward is :func:`trainer.buffers.preset_reward` of its stored events (demonstrations too)
    with the constants of the run's scenario config ``env_config``: Eq. 1 on the ``fapl``
    preset, CrowdNav's reward on ``crowdnav``.
    """

    name = "handcrafted"

    def __init__(self, env_config: FaplConfig | CrowdNavConfig) -> None:
        self.fn = preset_reward(env_config)

    def prepare(self, buffers: Sequence[ReplayBuffer]) -> None:
        """Label every stored row (demonstrations come without a reward)."""
        for b in buffers:
            b.relabel(self.fn)

    def label(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, **events: np.ndarray
    ) -> np.ndarray:
        """Rewards (n,) float32 for new rows with the buffer's event columns as keywords."""
        return self.fn(obs, actions, next_obs, _events(**events))

    def sample(
        self, buffers: Sequence[ReplayBuffer], batch_size: int, rng: np.random.Generator
    ) -> tuple[ReplayBatch, dict[str, float]]:
        return sample_union(buffers, batch_size, rng), {}

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        pass


_COLUMNS = ("obs", "actions", "next_obs", "terminated", "truncated")


def _gather(buffers: Sequence[ReplayBuffer], idx: np.ndarray, columns: Sequence[str]) -> dict:
    """Rows ``idx`` of the union of ``buffers`` (buffer 0's rows first), labelled or not."""
    sizes = np.array([len(b) for b in buffers])
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    which = np.searchsorted(offsets, idx, side="right") - 1
    out: dict[str, np.ndarray] = {}
    for col in columns:
        first = getattr(buffers[0], col)
        out[col] = np.empty((len(idx), *first.shape[1:]), first.dtype)
    for i, buf in enumerate(buffers):
        sel = np.flatnonzero(which == i)
        if sel.size:
            local = idx[sel] - offsets[i]
            for col in columns:
                out[col][sel] = getattr(buf, col)[local]
    return out


class EntropyReward:
    """Curious exploration's training reward (:class:`trainer.reward.Reward`): the k-NN state
    entropy of s_{t+1} (Eq. 6), per minibatch.

    For each update a minibatch is drawn uniformly from EB U B (labelled or not: the
    reward is computed, not read) and rewarded with
    :class:`trainer.entropy.StateEntropyReward` -- log(1 + mean distance to the k nearest
    neighbours) in the representation phi of :mod:`trainer.entropy`, divided by the running
    standard deviation of all rewards so far -- against a reference set of buffer states:
    every s' of EB U B while they hold at most ``reference_size`` rows, else a uniform sample
    of ``reference_size`` of them drawn without replacement for this minibatch (bounded cost
    per update on a CPU; a sample estimates the same neighbourhood sparsity, at a scale the
    running normalisation absorbs). A minibatch row is never its own neighbour.
    Rows are stored without reward (:meth:`label` returns None). ``ends``: "bootstrap"
    (default) gives the minibatch no terminations, so a collision or goal end bootstraps like
    a time-out; "terminal" keeps the rows' own (``TrainConfig.entropy_ends``).
    """

    name = "entropy"

    def __init__(
        self, spec: ObsSpec, k: int = 5, reference_size: int = 16_384, ends: str = "bootstrap"
    ) -> None:
        if (
            isinstance(reference_size, bool)
            or not isinstance(reference_size, int)
            or reference_size <= k
        ):
            raise ValueError(f"reference_size must be an int > k={k}, got {reference_size!r}")
        if ends not in ("bootstrap", "terminal"):
            raise ValueError(f"ends must be 'bootstrap' or 'terminal', got {ends!r}")
        self.fn = StateEntropyReward(spec, EntropyConfig(k=k))
        self.reference_size = reference_size
        self.ends = ends

    def prepare(self, buffers: Sequence[ReplayBuffer]) -> None:
        """Nothing to label: the reward is computed for each minibatch."""

    def label(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, **events: np.ndarray
    ) -> None:
        return None

    def sample(
        self, buffers: Sequence[ReplayBuffer], batch_size: int, rng: np.random.Generator
    ) -> tuple[ReplayBatch, dict[str, float]]:
        total = sum(len(b) for b in buffers)
        k = self.fn.config.k
        if total <= k:
            raise ValueError(f"the k-NN entropy needs more than k={k} stored states, got {total}")
        draw = rng.integers(0, total, size=batch_size)
        rows = _gather(buffers, draw, _COLUMNS)
        if total <= self.reference_size:
            ref_idx = np.arange(total)
            self_index = draw
        else:
            ref_idx = np.sort(rng.choice(total, size=self.reference_size, replace=False))
            pos = np.minimum(np.searchsorted(ref_idx, draw), len(ref_idx) - 1)
            self_index = np.where(ref_idx[pos] == draw, pos, -1)
        reference = _gather(buffers, ref_idx, ("next_obs",))["next_obs"]
        raw = self.fn.raw(rows["next_obs"], reference, torch.from_numpy(self_index))
        self.fn.stats.update(raw)
        reward = self.fn.normalize(raw)

        def t(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a))

        batch = ReplayBatch(
            t(rows["obs"]),
            t(rows["actions"]),
            t(rows["next_obs"]),
            reward.contiguous(),
            t(rows["terminated"].astype(np.float32) * (self.ends == "terminal")),
            t(rows["truncated"].astype(np.float32)),
        )
        extra = {
            "charts/entropy_reward": float(reward.mean()),
            "charts/entropy_raw": float(raw.mean()),
            "charts/entropy_scale": self.fn.stats.std,
        }
        return batch, extra

    def state_dict(self) -> dict[str, Any]:
        return self.fn.state_dict()

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.fn.load_state_dict(state)


def make_reward(cfg: TrainConfig, spec: ObsSpec) -> HandcraftedReward | EntropyReward:
    """The training reward (:class:`trainer.reward.Reward`) of ``cfg.reward``:
    :class:`HandcraftedReward` or :class:`EntropyReward`."""
    if cfg.reward == "handcrafted":
        # the run's env: trainer.train builds CrowdVectorEnv(num_envs, preset, humans)
        return HandcraftedReward(make_config(cfg.preset, humans=cfg.humans))
    if cfg.reward == "entropy":
        return EntropyReward(spec, cfg.entropy_k, cfg.entropy_reference, cfg.entropy_ends)
    raise ValueError(f"TrainConfig.reward: unknown reward {cfg.reward!r}")
