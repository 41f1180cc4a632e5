"""Resumable checkpoints of a training run, written atomically into ``<run>/checkpoint/``.

A checkpoint holds everything the training loop's future depends on, so that resuming
gives bit for bit the run an uninterrupted process would have produced:

    file          content
    agent.pt      SAC.state_dict(): actor, critics, target critics, encoders, Adam state,
                  log(alpha), both torch noise generators, update count (torch.save)
    buffers.npz   every column of EB and B (rows as stored, with pos and full), as
                  ReplayBuffer.state_dict()
    state.pkl     the vector env object itself (worlds, per-world numpy Generators, queued
                  cases, autoreset flags), the loop's current observation, the loop state
                  (counters, per-world episode bookkeeping, the numpy Generator's state)
                  and the entropy reward's running statistics
    meta.json     human-readable summary: format version, config, counters, logger offset

``state.pkl`` is a pickle: load checkpoints you wrote yourself only (pickle runs code).

Atomicity: everything is written into ``checkpoint.tmp/``, then the previous checkpoint is
renamed to ``checkpoint.old/``, the new one into place, and the old one deleted. A crash
at any moment leaves either a complete ``checkpoint/`` or a complete ``checkpoint.old/``;
:func:`load_checkpoint` takes the former, else the latter.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = [
    "FORMAT_VERSION",
    "Checkpoint",
    "save_checkpoint",
    "load_checkpoint",
    "has_checkpoint",
    "read_meta",
]

FORMAT_VERSION = 1
_DIR, _TMP, _OLD = "checkpoint", "checkpoint.tmp", "checkpoint.old"


@dataclass
class Checkpoint:
    """What :func:`load_checkpoint` returns (and :func:`save_checkpoint` takes)."""

    config: dict[str, Any]
    agent: dict[str, Any]
    buffers: dict[str, dict[str, Any]]  # name ("EB", "B") -> ReplayBuffer.state_dict()
    state: dict[str, Any]  # pickled objects: env, obs, loop, reward state
    logger: dict[str, int]  # MetricLogger.state()
    counters: dict[str, Any]  # for humans: episodes, global step, updates


def _buffers_to_npz(buffers: dict[str, dict[str, Any]]) -> dict[str, np.ndarray]:
    flat: dict[str, np.ndarray] = {}
    for name, st in buffers.items():
        if "/" in name:
            raise ValueError(f"buffer name must not contain '/', got {name!r}")
        for key, value in st.items():
            flat[f"{name}/{key}"] = np.asarray(value)
    return flat


def _buffers_from_npz(data: Any) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for full in data.files:
        name, key = full.split("/", 1)
        value = data[full]
        if value.ndim == 0:
            value = value.item()
        out.setdefault(name, {})[key] = value
    return out


def save_checkpoint(run_dir: str | os.PathLike[str], ckpt: Checkpoint) -> Path:
    """Write ``ckpt`` into ``run_dir/checkpoint`` atomically; returns that directory."""
    run = Path(run_dir)
    tmp, final, old = run / _TMP, run / _DIR, run / _OLD
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    torch.save(ckpt.agent, tmp / "agent.pt")
    np.savez(tmp / "buffers.npz", **_buffers_to_npz(ckpt.buffers))
    with open(tmp / "state.pkl", "wb") as f:
        pickle.dump(ckpt.state, f, protocol=pickle.HIGHEST_PROTOCOL)
    meta = {
        "format_version": FORMAT_VERSION,
        "config": ckpt.config,
        "logger": ckpt.logger,
        "counters": ckpt.counters,
    }
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    for p in tmp.iterdir():  # make the files durable before they become the checkpoint
        with open(p, "rb") as f:
            os.fsync(f.fileno())
    if old.exists():
        shutil.rmtree(old)
    if final.exists():
        final.rename(old)
    tmp.rename(final)
    if old.exists():
        shutil.rmtree(old)
    return final


def has_checkpoint(run_dir: str | os.PathLike[str]) -> bool:
    run = Path(run_dir)
    return (run / _DIR / "meta.json").is_file() or (run / _OLD / "meta.json").is_file()


def _source(run: Path) -> Path:
    src = run / _DIR
    return src if (src / "meta.json").is_file() else run / _OLD


def read_meta(run_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """The checkpoint's ``meta.json`` (format version, config, counters, logger state),
    without loading the rest; ValueError when there is no checkpoint."""
    run = Path(run_dir)
    src = _source(run)
    if not (src / "meta.json").is_file():
        raise ValueError(f"no checkpoint in {str(run)!r} (expected {str(run / _DIR)!r})")
    return json.loads((src / "meta.json").read_text())


def load_checkpoint(run_dir: str | os.PathLike[str]) -> Checkpoint:
    """Read the checkpoint of ``run_dir`` (see the module docstring for which one).

    Raises ValueError when there is none or its format version is not this code's.
    """
    run = Path(run_dir)
    meta = read_meta(run)
    src = _source(run)
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"checkpoint {str(src)!r} has format version {meta.get('format_version')!r}; this "
            f"trainer reads version {FORMAT_VERSION}"
        )
    # weights_only=False: the agent's state holds plain dicts/tensors, but also the config
    # dict with tuples; it is our own file (see the module docstring).
    agent = torch.load(src / "agent.pt", map_location="cpu", weights_only=False)
    with np.load(src / "buffers.npz", allow_pickle=False) as data:
        buffers = _buffers_from_npz(data)
    with open(src / "state.pkl", "rb") as f:
        state = pickle.load(f)
    return Checkpoint(
        config=meta["config"],
        agent=agent,
        buffers=buffers,
        state=state,
        logger=meta["logger"],
        counters=meta["counters"],
    )
