"""``SACConfig``: the hyper-parameters of SAC (:mod:`trainer.sac`), in a module of its own that
imports no torch, so the command line can read its fields and defaults (``fapl train
--help``; the fields that are options carry a :func:`trainer.flags.flag`) without loading
torch. :mod:`trainer.sac` exports it too.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from trainer.flags import SAC, flag, sizes

__all__ = ["SACConfig"]


@dataclass(frozen=True)
class SACConfig:
    """Hyper-parameters of SAC. Defaults: the paper where it gives them, else SB3/CleanRL.

    The minibatch size and the update-to-data ratio belong to the training loop's config.
    Every field is validated at construction: a bad value raises ``ValueError`` naming it.
    """

    gamma: float = field(default=0.99, metadata=flag("discount", SAC))
    """Discount factor gamma of Eq. 2 (per env step; dt = 0.25 s in the fapl preset)."""
    tau: float = field(default=0.005, metadata=flag("Polyak coefficient", SAC))
    """Polyak coefficient: target <- (1 - tau) target + tau online after every update."""
    actor_lr: float = field(
        default=2e-4,
        metadata=flag(
            "learning rate of actor, critics and alpha",
            SAC,
            name="lr",
            sets=("critic_lr", "alpha_lr"),
        ),
    )
    """Adam learning rate of the actor (paper: 2e-4)."""
    critic_lr: float = 2e-4
    """Adam learning rate of the twin critics and the shared encoder (paper: 2e-4)."""
    alpha_lr: float = 2e-4
    """Adam learning rate of log(alpha) (paper's single rate, 2e-4)."""
    hidden_sizes: tuple[int, ...] = field(
        default=(256, 256),
        metadata=flag("hidden layer widths, e.g. 256,256", SAC, parse=sizes),
    )
    """Hidden layer widths of the actor and of each critic (SB3's SAC net_arch [256, 256])."""
    encoder: str = field(default="attention", metadata=flag("attention | flat", SAC))
    """Observation encoder: "attention" (SARL-style pooling of visible humans) or "flat"
    (identity on the flat vector, like SB3's MlpPolicy)."""
    encoder_human_hidden: int = 64
    """Hidden width of the encoder's per-human MLP."""
    encoder_embed_dim: int = 64
    """Per-human embedding (and pooled) width of the encoder."""
    encoder_attention_hidden: int = 64
    """Hidden width of the encoder's attention-score MLP."""
    encoder_robot_dim: int = 64
    """Width of the encoder's robot-state embedding."""
    init_alpha: float = field(default=0.1, metadata=flag("initial temperature", SAC))
    """Initial temperature alpha (> 0). 0.1 rather than SB3's 1.0: the fapl rewards are
    O(0.1-1) per episode, so alpha = 1 would drown them for the first ~10^4 updates."""
    autotune: bool = True
    """Learn alpha towards ``target_entropy``; False keeps alpha = init_alpha."""
    target_entropy: float | None = None
    """Target policy entropy in nats; None means -|A| (-2 for (vx, vy))."""
    log_std_min: float = -5.0
    """Lower bound of the actor's log standard deviation (pre-tanh)."""
    log_std_max: float = 2.0
    """Upper bound of the actor's log standard deviation (pre-tanh)."""
    matmul_precision: str = "float32"
    """"float32" (exact, the default) or "bfloat16": the networks' matrix products run under
    bfloat16 autocast (weights, Adam and every loss stay float32; network outputs are cast
    back before the log-densities and TD targets). About 1.7x faster matmuls on CPUs with
    AVX512-BF16, at ~0.4% relative rounding of each layer's output. Needs native bfloat16
    (:func:`trainer.capability.require_bf16`, checked when the agent is built)."""

    def __post_init__(self) -> None:
        def bad(name: str, expected: str) -> ValueError:
            return ValueError(f"SACConfig.{name} must be {expected}, got {getattr(self, name)!r}")

        def real(name: str) -> float:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise bad(name, "a finite number")
            return float(v)

        if not 0.0 <= real("gamma") < 1.0:
            raise bad("gamma", "in [0, 1)")
        if not 0.0 < real("tau") <= 1.0:
            raise bad("tau", "in (0, 1]")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "init_alpha"):
            if real(name) <= 0.0:
                raise bad(name, "> 0")
        sizes = self.hidden_sizes
        if (
            not isinstance(sizes, tuple | list)
            or len(sizes) == 0
            or not all(isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in sizes)
        ):
            raise bad("hidden_sizes", "a non-empty tuple of positive ints")
        object.__setattr__(self, "hidden_sizes", tuple(sizes))
        if self.encoder not in ("attention", "flat"):
            raise bad("encoder", "'attention' or 'flat'")
        for name in (
            "encoder_human_hidden",
            "encoder_embed_dim",
            "encoder_attention_hidden",
            "encoder_robot_dim",
        ):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise bad(name, "a positive int")
        if self.matmul_precision not in ("float32", "bfloat16"):
            raise bad("matmul_precision", "'float32' or 'bfloat16'")
        if not isinstance(self.autotune, bool):
            raise bad("autotune", "a bool")
        if self.target_entropy is not None:
            real("target_entropy")
        if real("log_std_min") >= real("log_std_max"):
            raise ValueError(
                f"SACConfig.log_std_min ({self.log_std_min}) must be < log_std_max ({self.log_std_max})"
            )

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> SACConfig:
        """Build from a mapping (e.g. a saved checkpoint); unknown keys raise ValueError."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"SACConfig: unknown field(s) {unknown}; known: {sorted(known)}")
        values = dict(values)
        if "hidden_sizes" in values:
            values["hidden_sizes"] = tuple(values["hidden_sizes"])
        return cls(**values)
