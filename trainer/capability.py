"""What the torch build can run on this CPU, found out once by trying it.

Every precision and backend choice in the trainer asks :func:`capabilities` instead of
assuming: SAC's ``matmul_precision`` (:mod:`trainer.sac`), the reward ensemble's
``precision`` and ``backend`` (:mod:`trainer.reward_model`) and the benchmarks. Two answers:

- ``onednn``: oneDNN's fused linear + activation kernel (``torch.ops.mkldnn._linear_pointwise``,
  what ``torch.compile`` emits on CPU) exists and runs in float32;
- ``bf16``: the CPU multiplies bfloat16 matrices natively -- the same kernel runs in bfloat16.
  On x86 that needs AVX512-BF16 or AMX (Zen 4, Sapphire Rapids); an AVX2-only CPU (e.g. AMD
  EPYC Rome/Milan) has neither, and oneDNN then refuses to build the kernel at all
  ("could not create a primitive descriptor"), while aten's bfloat16 matmul only emulates
  it -- slower than float32 *and* rounded, so it is never worth choosing. An AVX-512 CPU
  without AVX512-BF16 (Skylake to Ice Lake Xeons) is the third kind: oneDNN does build the
  kernel there, emulating bf16 with AVX-512 instructions, so on x86 the answer also needs
  one of the two flags.

The probe is a real call on a tiny matrix, not only a reading of CPU flags, so it also
answers for a torch build without oneDNN or a CPU this module has never heard of; the flags
are reported beside it (:func:`fapl.machine.cpu_info`) to explain the answer.

Choices that follow from the answers: ``backend="auto"`` picks oneDNN only where it runs in
the asked precision; asking explicitly for bfloat16 without native support, or for oneDNN
where it cannot run, raises a ``ValueError`` that names the missing capability.

Tests put either answer in place with :func:`forced`, so both the fast path and the fallback
are exercised on every machine (a forced ``bf16=True`` on a CPU without it still runs the
aten path, emulated, which is what those tests need; the real oneDNN bf16 kernel is tested
only where it exists).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import platform
from collections.abc import Iterator
from dataclasses import dataclass

import torch

from fapl.machine import cpu_info

#: x86 CPU flags of hardware bfloat16 matrix products.
X86_BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16"})

__all__ = [
    "X86_BF16_FLAGS",
    "Capabilities",
    "capabilities",
    "detect",
    "forced",
    "require_bf16",
    "require_onednn",
]


@dataclass(frozen=True)
class Capabilities:
    """The probe's answers (module docstring) and the CPU they were found on."""

    onednn: bool
    """oneDNN's fused linear kernel runs (float32)."""
    bf16: bool
    """Native bfloat16 matrix products (oneDNN's bf16 linear kernel runs)."""
    cpu_model: str
    cpu_flags: tuple[str, ...]

    def describe(self) -> str:
        flags = " ".join(self.cpu_flags) or "none of the relevant flags"
        return f"{self.cpu_model} ({flags})"


def _linear_runs(dtype: torch.dtype) -> bool:
    """oneDNN's fused linear + LeakyReLU builds and runs on a 4x8 matrix in ``dtype``."""
    if not torch.backends.mkldnn.is_available() or not hasattr(
        torch.ops.mkldnn, "_linear_pointwise"
    ):
        return False
    x = torch.ones(4, 8, dtype=dtype)
    w = torch.ones(16, 8, dtype=dtype)
    b = torch.zeros(16, dtype=dtype)
    try:
        y = torch.ops.mkldnn._linear_pointwise(x, w, b, "leaky_relu", [0.01], "")
    except RuntimeError:
        return False
    return bool(torch.all(y.float() == 8.0))


@functools.cache
def detect() -> Capabilities:
    """Probe this machine once (cached for the process)."""
    info = cpu_info()
    onednn = _linear_runs(torch.float32)
    flags = set(info["cpu_flags"])  # type: ignore[arg-type]
    # On x86 a kernel that runs is not yet native: on AVX-512 CPUs without AVX512-BF16
    # (Skylake .. Ice Lake Xeons) oneDNN builds its bf16 kernels anyway, converting in
    # software -- slower than float32. There the flags decide; elsewhere the probe does.
    hardware = platform.machine() not in ("x86_64", "AMD64") or bool(X86_BF16_FLAGS & flags)
    return Capabilities(
        onednn=onednn,
        bf16=onednn and hardware and _linear_runs(torch.bfloat16),
        cpu_model=str(info["cpu_model"]),
        cpu_flags=tuple(info["cpu_flags"]),  # type: ignore[arg-type]
    )


_forced: Capabilities | None = None


def capabilities() -> Capabilities:
    """What this process may use: the probe's answers, or what :func:`forced` put in place."""
    return _forced if _forced is not None else detect()


@contextlib.contextmanager
def forced(**answers: bool) -> Iterator[Capabilities]:
    """Within the block, :func:`capabilities` gives the probe's answers with ``answers``
    (``onednn=``, ``bf16=``) replaced: how tests take the path of the other CPU kind."""
    global _forced
    before = _forced
    _forced = dataclasses.replace(capabilities(), **answers)
    try:
        yield _forced
    finally:
        _forced = before


def require_bf16(what: str) -> None:
    """Raise ``ValueError`` naming the missing capability unless bfloat16 is native here."""
    caps = capabilities()
    if not caps.bf16:
        raise ValueError(
            f"{what} needs native bfloat16 matrix products (CPU flag avx512_bf16 or amx_bf16)"
            f" and this CPU has none: {caps.describe()}; without them bfloat16 is only emulated,"
            " slower than float32 and rounded -- use float32"
        )


def require_onednn(what: str) -> None:
    """Raise ``ValueError`` unless oneDNN's fused linear kernel runs in this torch build."""
    caps = capabilities()
    if not caps.onednn:
        raise ValueError(
            f"{what} needs oneDNN's fused linear kernel (torch.ops.mkldnn._linear_pointwise),"
            f" which this torch build cannot run on {caps.describe()}"
        )
