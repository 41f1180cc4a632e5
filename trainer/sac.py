"""Soft Actor-Critic (Haarnoja et al. 2018) as the paper's Eq. 2-4 state it, fast on a CPU.

Networks (all float32):

- an observation encoder (:mod:`trainer.encoder`; SARL-style attention over visible humans,
  or the identity for plain-MLP mode), shared by the actor and the critics;
- twin soft Q-functions Q_theta1, Q_theta2 on [features, action], evaluated as *one* module
  whose weights are stacked (2, in, out) so each layer of both critics is a single
  ``torch.baddbmm`` (:class:`trainer.mlp.StackedMLP`);
- target critics Q_theta_bar (and a target copy of the encoder), Polyak-averaged after every
  update: theta_bar <- (1 - tau) theta_bar + tau theta (one fused ``_foreach_lerp_``);
- a tanh-squashed Gaussian actor: u ~ N(mu(f), sigma(f)), a = v_max * tanh(u) per axis,
  where v_max is the robot's maximum speed read from the observation (m/s), so the action
  (vx, vy) never asks for more than v_max along an axis (the env clips the norm);
- a learnt temperature alpha = exp(log_alpha) with target entropy -|A| (Haarnoja et al.
  2018b), unless ``autotune=False``.

Losses, for a minibatch (s, a, r, s', d) with d = terminated (time-outs are *not*
terminations: a truncated step bootstraps like any other, as the buffers keep them apart):

    y         = r + gamma (1 - d) [min_j Q_bar_j(s', a') - alpha log pi(a'|s')],  a' ~ pi(.|s')
    L_Q       = sum_j 1/2 mean (Q_j(s, a) - y)^2                                   (Eq. 2-3)
    L_pi      = mean [alpha log pi(a~|s) - min_j Q_j(s, a~)],  a~ ~ pi(.|s) (reparametrised) (Eq. 4)
    L_alpha   = -mean [log_alpha (log pi(a~|s) + target_entropy)]

Gradient flow: the encoder is trained by L_Q only; the actor sees the encoder features
detached (as SAC-AE and DrQ do: the critic's TD signal shapes the representation, the actor
loss would otherwise chase the critic's features). The critic weights inside L_pi are
detached too, so L_pi only moves the actor and no critic weight gradient is computed for it.
Because each loss then touches disjoint parameters, the three are summed and minimised by
one backward pass and one Adam step (param groups with their own learning rates): the
simultaneous update of the original SAC algorithm, in which the actor and temperature see
the critic and alpha from before this step. Only the encoder passes of s and s' run twice
(online and target); everything else is one batched call.

Precision: float32 throughout by default. ``matmul_precision="bfloat16"`` runs the
networks' matrix products under bfloat16 autocast (parameters, gradients, Adam, the
log-densities and the TD targets stay float32); it is an explicit speed/precision trade
measured in bench/trainer.py, and needs a CPU with native bfloat16 (:mod:`trainer.capability`;
building the agent elsewhere raises a ``ValueError`` naming the missing flag).

Randomness comes from two ``torch.Generator`` seeded from ``seed``: one for update noise,
one for ``act`` (so evaluating a policy never changes the training noise stream). Both are
in ``state_dict``. Threads: the caller sets ``torch.set_num_threads``; this module never does.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping
from dataclasses import asdict
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from trainer import capability
from trainer.encoder import make_encoder
from trainer.mlp import StackedMLP
from trainer.obs import V_MAX, ObsSpec
from trainer.sac_config import SACConfig

__all__ = ["SACConfig", "Actor", "SACLosses", "SAC", "METRIC_KEYS"]

_LOG_2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
# v_max below this (m/s) is treated as this: a robot that cannot move would make
# log(v_max) = -inf in the squashing Jacobian.
_MIN_SPEED = 1e-3

METRIC_KEYS = (
    "losses/qf1_values",
    "losses/qf2_values",
    "losses/qf1_loss",
    "losses/qf2_loss",
    "losses/qf_loss",
    "losses/actor_loss",
    "losses/alpha",
    "losses/alpha_loss",
    "losses/entropy",
)
"""Keys of the dict :meth:`SAC.update` returns (CleanRL's names, plus the policy entropy
estimate -mean log pi(a~|s) in nats). ``losses/alpha`` is the temperature used in this
update (before its own step)."""


class Actor(nn.Module):
    """Gaussian policy head: features (B, F) -> mean (B, A), log_std (B, A) (pre-tanh).

    log_std is squashed smoothly into [log_std_min, log_std_max] (as CleanRL does) rather
    than clipped, so its gradient never vanishes at the bounds.
    """

    def __init__(
        self,
        feature_dim: int,
        action_dim: int,
        hidden_sizes: tuple[int, ...],
        log_std_min: float,
        log_std_max: float,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = feature_dim
        for h in hidden_sizes:
            layers += [nn.Linear(width, h), nn.ReLU(inplace=True)]
            width = h
        self.trunk = nn.Sequential(*layers)
        self.head = nn.Linear(width, 2 * action_dim)  # mean and log_std in one GEMM
        self.action_dim = action_dim
        self.log_std_min = float(log_std_min)
        self.log_std_max = float(log_std_max)

    def forward(self, features: Tensor) -> tuple[Tensor, Tensor]:
        mean, raw = self.head(self.trunk(features)).chunk(2, dim=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (
            torch.tanh(raw) + 1.0
        )
        return mean, log_std


def squashed_sample(
    mean: Tensor, log_std: Tensor, noise: Tensor, v_max: Tensor
) -> tuple[Tensor, Tensor]:
    """Reparametrised tanh-Gaussian sample and its log-density.

    u = mean + exp(log_std) * noise, a = v_max * tanh(u) (per axis). Returns a (B, A) in
    m/s and log pi(a|s) (B,) in nats w.r.t. the action in m/s:
    sum_i [log N(u_i) - log(1 - tanh(u_i)^2) - log v_max], with the stable identity
    log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)).
    """
    u = mean + log_std.exp() * noise
    action = torch.tanh(u) * v_max[:, None]
    log_det = 2.0 * (_LOG_2 - u - F.softplus(-2.0 * u))
    logp = (-0.5 * noise.square() - log_std - _HALF_LOG_2PI - log_det).sum(dim=1)
    logp = logp - mean.shape[1] * torch.log(v_max)
    return action, logp


class SACLosses(NamedTuple):
    """The terms of one SAC update (tensors; the loss terms carry autograd graphs)."""

    qf_loss: Tensor  # (), sum of both critics' 1/2 MSE
    qf_losses: Tensor  # (2,), per critic
    q_values: Tensor  # (2, B), Q_j(s, a)
    target: Tensor  # (B,), the TD target y (no graph)
    actor_loss: Tensor  # ()
    alpha_loss: Tensor  # () (zero without autotune)
    log_prob: Tensor  # (B,), log pi(a~|s) of the reparametrised actions
    alpha: Tensor  # (), temperature used


class SAC:
    """SAC agent over flat crowd observations (see the module docstring).

    Args:
        obs_spec: layout of the flat observation (:class:`trainer.obs.ObsSpec`).
        action_dim: |A|, 2 for (vx, vy).
        config: hyper-parameters (:class:`SACConfig`).
        device: torch device (CPU is the target).
        seed: seeds the parameter initialisation and both noise generators; the same seed
            and the same sequence of calls give bit-identical results.
    """

    def __init__(
        self,
        obs_spec: ObsSpec,
        action_dim: int = 2,
        config: SACConfig | None = None,
        device: str | torch.device = "cpu",
        seed: int = 0,
    ) -> None:
        if not isinstance(obs_spec, ObsSpec):
            raise ValueError(f"obs_spec must be an ObsSpec, got {obs_spec!r}")
        if isinstance(action_dim, bool) or not isinstance(action_dim, int) or action_dim < 1:
            raise ValueError(f"action_dim must be a positive int, got {action_dim!r}")
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be a non-negative int, got {seed!r}")
        self.spec = obs_spec
        self.action_dim = action_dim
        self.config = config if config is not None else SACConfig()
        self.device = torch.device(device)
        c = self.config
        self.target_entropy = float(-action_dim if c.target_entropy is None else c.target_entropy)

        init_seed, update_seed, act_seed = (
            int(s) for s in np.random.SeedSequence(int(seed)).generate_state(3)
        )
        # Parameter init draws from torch's global RNG; fork it so the init depends on
        # `seed` only and the caller's global RNG state is left as it was.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(init_seed)
            self.encoder = make_encoder(
                c.encoder,
                obs_spec,
                **(
                    {
                        "human_hidden": c.encoder_human_hidden,
                        "embed_dim": c.encoder_embed_dim,
                        "attention_hidden": c.encoder_attention_hidden,
                        "robot_dim": c.encoder_robot_dim,
                    }
                    if c.encoder == "attention"
                    else {}
                ),
            ).to(self.device)
            feat = self.encoder.out_dim
            self.critic = StackedMLP(2, feat + action_dim, c.hidden_sizes, 1).to(self.device)
            self.actor = Actor(feat, action_dim, c.hidden_sizes, c.log_std_min, c.log_std_max).to(
                self.device
            )
        self.target_encoder = copy.deepcopy(self.encoder)
        self.target_critic = copy.deepcopy(self.critic)
        for p in (*self.target_encoder.parameters(), *self.target_critic.parameters()):
            p.requires_grad_(False)
        self._online = [*self.encoder.parameters(), *self.critic.parameters()]
        self._target = [*self.target_encoder.parameters(), *self.target_critic.parameters()]

        self.log_alpha = torch.tensor(
            math.log(c.init_alpha),
            dtype=torch.float32,
            device=self.device,
            requires_grad=c.autotune,
        )
        groups: list[dict[str, Any]] = [
            {"params": self._online, "lr": c.critic_lr},
            {"params": list(self.actor.parameters()), "lr": c.actor_lr},
        ]
        if c.autotune:
            groups.append({"params": [self.log_alpha], "lr": c.alpha_lr})
        # fused=True: one C++ kernel for every parameter of every group (CPU supported).
        self.optimizer = torch.optim.Adam(groups, fused=True)

        self._bf16 = c.matmul_precision == "bfloat16"
        if self._bf16:
            capability.require_bf16("SACConfig.matmul_precision='bfloat16'")
        self._update_gen = torch.Generator(self.device).manual_seed(update_seed)
        self._act_gen = torch.Generator(self.device).manual_seed(act_seed)
        self.num_updates = 0

    # ------------------------------------------------------------------- network calls
    def _amp(self) -> torch.autocast:
        """bfloat16 autocast when ``matmul_precision="bfloat16"`` (a no-op otherwise).

        One region spans a whole loss computation so the weights are cast once per update
        (autocast caches casts until its outermost region exits); autocast only lowers
        matmul-like ops, and the helpers below cast network outputs back to float32.
        """
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self._bf16)

    def _policy(self, encoder: nn.Module | None, x: Tensor) -> tuple[Tensor, Tensor]:
        """Actor head on ``encoder(x)`` (or on features ``x``); float32 mean, log_std."""
        mean, log_std = self.actor(x if encoder is None else encoder(x))
        return mean.float(), log_std.float()

    def _q(
        self,
        critic: StackedMLP,
        encoder: nn.Module | None,
        x: Tensor,
        actions: Tensor,
        detach_params: bool = False,
    ) -> Tensor:
        """Both critics on [encoder(x) (or features x), actions]; float32 (2, B)."""
        features = x if encoder is None else encoder(x)
        return critic(torch.cat([features.float(), actions], 1), detach_params).float()

    # ----------------------------------------------------------------------------- acting
    def _v_max(self, obs: Tensor) -> Tensor:
        return obs[:, V_MAX].clamp(min=_MIN_SPEED)

    def act(self, obs: np.ndarray | Mapping[str, Any], deterministic: bool = False) -> np.ndarray:
        """Actions (B, A) float32 in m/s for flat observations (B, D) (or (D,) -> (A,)).

        Also accepts a Dict observation (single or batched). ``deterministic`` returns
        v_max * tanh(mean), otherwise a sample drawn from the act generator.
        """
        flat = self.spec.flatten(obs) if isinstance(obs, Mapping) else np.asarray(obs, np.float32)
        single = flat.ndim == 1
        if single:
            flat = flat[None]
        if flat.ndim != 2 or flat.shape[1] != self.spec.dim:
            raise ValueError(
                f"obs must have shape ({self.spec.dim},) or (B, {self.spec.dim}), got {flat.shape}"
            )
        if not np.isfinite(flat).all():
            raise ValueError("obs contains NaN or inf")
        x = torch.from_numpy(np.ascontiguousarray(flat)).to(self.device)
        with torch.inference_mode(), self._amp():
            mean, log_std = self._policy(self.encoder, x)
            v_max = self._v_max(x)
            if deterministic:
                action = torch.tanh(mean) * v_max[:, None]
            else:
                noise = torch.randn(mean.shape, generator=self._act_gen, device=self.device)
                action, _ = squashed_sample(mean, log_std, noise, v_max)
        out = action.cpu().numpy()
        return out[0] if single else out

    # ---------------------------------------------------------------------------- learning
    def losses(self, batch: Any, noise: Tensor | None = None) -> SACLosses:
        """All loss terms for one minibatch (the batch NamedTuple of :mod:`trainer.buffers`).

        ``batch`` needs ``obs`` (B, D), ``actions`` (B, A), ``next_obs`` (B, D), ``rewards``
        (B,), ``terminations`` (B,) float 0/1. ``noise`` (2, B, A) standard normal: [0] for
        a' at s', [1] for a~ at s; drawn from the update generator when None.
        """
        obs, actions, next_obs = batch.obs, batch.actions, batch.next_obs
        rewards, terms = batch.rewards, batch.terminations
        n = obs.shape[0]
        if noise is None:
            noise = torch.randn(
                (2, n, self.action_dim), generator=self._update_gen, device=self.device
            )
        with self._amp():
            return self._losses(obs, actions, next_obs, rewards, terms, noise)

    def _losses(
        self,
        obs: Tensor,
        actions: Tensor,
        next_obs: Tensor,
        rewards: Tensor,
        terms: Tensor,
        noise: Tensor,
    ) -> SACLosses:
        c = self.config
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            mean, log_std = self._policy(self.encoder, next_obs)
            next_action, next_logp = squashed_sample(mean, log_std, noise[0], self._v_max(next_obs))
            q_next = self._q(self.target_critic, self.target_encoder, next_obs, next_action)
            soft_v = q_next.amin(dim=0) - alpha * next_logp
            target = rewards + c.gamma * (1.0 - terms) * soft_v
        features = self.encoder(obs).float()
        q = self._q(self.critic, None, features, actions)  # (2, B)
        qf_losses = 0.5 * (q - target).square().mean(dim=1)
        detached = features.detach()
        mean, log_std = self._policy(None, detached)
        pi_action, logp = squashed_sample(mean, log_std, noise[1], self._v_max(obs))
        q_pi = self._q(self.critic, None, detached, pi_action, detach_params=True).amin(dim=0)
        actor_loss = (alpha * logp - q_pi).mean()
        if c.autotune:
            alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        else:
            alpha_loss = torch.zeros((), device=self.device)
        return SACLosses(qf_losses.sum(), qf_losses, q, target, actor_loss, alpha_loss, logp, alpha)

    def update(self, batch: Any, *, return_metrics: bool = True) -> dict[str, float]:
        """One gradient step on critics+encoder, actor and temperature, then Polyak.

        Returns the :data:`METRIC_KEYS` dict (floats, one tensor->list conversion), or {}
        with ``return_metrics=False``.
        """
        out = self.losses(batch)
        loss = out.qf_loss + out.actor_loss
        if self.config.autotune:
            loss = loss + out.alpha_loss
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        with torch.no_grad():
            if self._target:
                torch._foreach_lerp_(self._target, self._online, self.config.tau)
        self.num_updates += 1
        if not return_metrics:
            return {}
        values = (
            torch.stack(
                [
                    out.q_values[0].mean(),
                    out.q_values[1].mean(),
                    out.qf_losses[0],
                    out.qf_losses[1],
                    out.qf_loss,
                    out.actor_loss,
                    out.alpha,
                    out.alpha_loss,
                    -out.log_prob.mean(),
                ]
            )
            .detach()
            .tolist()
        )
        return dict(zip(METRIC_KEYS, values, strict=True))

    @property
    def alpha(self) -> float:
        """Current temperature alpha."""
        return float(self.log_alpha.detach().exp())

    # ------------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume bit for bit: networks, targets, optimiser, RNGs.

        The tensors are copies (unlike ``nn.Module.state_dict``), so later updates never
        change a state taken earlier.
        """
        state = {
            "config": asdict(self.config),
            "obs_dim": self.spec.dim,
            "num_humans": self.spec.num_humans,
            "action_dim": self.action_dim,
            "encoder": self.encoder.state_dict(),
            "target_encoder": self.target_encoder.state_dict(),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "target_critic": self.target_critic.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "optimizer": self.optimizer.state_dict(),
            "update_generator": self._update_gen.get_state(),
            "act_generator": self._act_gen.get_state(),
            "num_updates": self.num_updates,
        }
        return copy.deepcopy(state)

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict` output; the config and shapes must match this agent."""
        saved = SACConfig.from_dict(state["config"])
        if saved != self.config:
            raise ValueError(f"checkpoint config {saved} differs from this agent's {self.config}")
        if (state["num_humans"], state["action_dim"]) != (self.spec.num_humans, self.action_dim):
            raise ValueError(
                f"checkpoint is for {state['num_humans']} humans / action_dim {state['action_dim']},"
                f" this agent has {self.spec.num_humans} / {self.action_dim}"
            )
        self.encoder.load_state_dict(state["encoder"])
        self.target_encoder.load_state_dict(state["target_encoder"])
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.target_critic.load_state_dict(state["target_critic"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.optimizer.load_state_dict(state["optimizer"])
        self._update_gen.set_state(state["update_generator"])
        self._act_gen.set_state(state["act_generator"])
        self.num_updates = int(state["num_updates"])
