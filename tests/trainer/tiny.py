"""The tiny training run the trainer tests share: small networks, a few worlds and humans,
an update every fourth transition, nothing written but the run itself. Each test file
adds what it is about (its episodes, demonstrations, evaluations, preference rounds)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from trainer.config import TrainConfig
from trainer.sac import SACConfig

TINY_SAC = SACConfig(
    hidden_sizes=(32, 32),
    encoder_human_hidden=16,
    encoder_embed_dim=8,
    encoder_attention_hidden=8,
    encoder_robot_dim=8,
)

TINY: dict[str, Any] = dict(
    num_envs=3,
    humans=3,
    learning_starts=64,
    batch_size=32,
    updates_per_step=0.25,
    checkpoint_every=0,
    progress=False,
    tensorboard=False,
    sac=TINY_SAC,
)


def tiny_config(out: Path, **kw: Any) -> TrainConfig:
    """:data:`TINY` into run directory ``out``, with ``kw`` on top."""
    return TrainConfig(**{**TINY, "out": str(out), **kw})
