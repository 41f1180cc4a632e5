"""What machine a figure came from: the CPU's model and the instruction-set flags that change
this project's speed (SIMD width, native bfloat16), read from ``/proc/cpuinfo``.

Every benchmark's JSON carries :func:`cpu_info` (the two CPU kinds these machines come in --
AVX2-only AMD EPYC and Zen 4 with AVX-512 and bf16 -- give different figures, and a reader
must know which gave which). It imports nothing heavy (no torch): envsim's and the server's
benchmarks use it too. What torch can actually *run* on this CPU is a different question,
answered by probing: :mod:`trainer.capability`.
"""

from __future__ import annotations

import functools
import os
import platform
from pathlib import Path

__all__ = ["RELEVANT_FLAGS", "cpu_info"]

#: The /proc/cpuinfo flags that decide which kernels run fast here, in the order reported.
RELEVANT_FLAGS = (
    "sse4_2",
    "avx",
    "avx2",
    "fma",
    "avx512f",
    "avx512_vnni",
    "avx512_bf16",
    "avx_vnni",
    "amx_tile",
    "amx_bf16",
)


def _read_cpuinfo(path: Path) -> tuple[str, set[str]]:
    model, flags = "", set()
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return model, flags
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip()
        if key == "model name" and not model:
            model = value.strip()
        elif key in ("flags", "Features") and not flags:  # x86 / arm64
            flags = set(value.split())
        if model and flags:
            break
    return model, flags


@functools.cache
def cpu_info(cpuinfo: str = "/proc/cpuinfo") -> dict[str, object]:
    """``{"cpu_model", "cpu_flags", "cpu_count", "machine"}``: the CPU's model name, which of
    :data:`RELEVANT_FLAGS` it has, the logical CPUs this process may use and the architecture.
    Falls back to :func:`platform.processor` where /proc/cpuinfo is absent (not Linux)."""
    model, flags = _read_cpuinfo(Path(cpuinfo))
    try:
        count = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        count = os.cpu_count() or 1
    return {
        "cpu_model": model or platform.processor() or "unknown",
        "cpu_flags": [f for f in RELEVANT_FLAGS if f in flags],
        "cpu_count": count,
        "machine": platform.machine(),
    }
