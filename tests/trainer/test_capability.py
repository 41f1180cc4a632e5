"""The capability probe: what it reports agrees with the CPU, and forcing it is scoped."""

from __future__ import annotations

import platform

import pytest

from fapl.machine import RELEVANT_FLAGS, cpu_info
from trainer import capability


def test_cpu_info_reads_model_and_relevant_flags(tmp_path):
    fake = tmp_path / "cpuinfo"
    fake.write_text(
        "processor\t: 0\nmodel name\t: AMD EPYC 7B13 64-Core Processor\n"
        "flags\t\t: fpu sse4_2 avx avx2 fma sha_ni\n\nprocessor\t: 1\n"
        "model name\t: ignored\nflags\t\t: avx512_bf16\n"
    )
    info = cpu_info(str(fake))
    assert info["cpu_model"] == "AMD EPYC 7B13 64-Core Processor"
    assert info["cpu_flags"] == ["sse4_2", "avx", "avx2", "fma"]  # first CPU, relevant only
    assert info["cpu_count"] >= 1 and info["machine"] == platform.machine()
    assert cpu_info(str(tmp_path / "missing"))["cpu_flags"] == []


def test_probe_agrees_with_the_cpu_flags():
    caps = capability.detect()
    assert set(caps.cpu_flags) <= set(RELEVANT_FLAGS)
    if platform.machine() == "x86_64" and not {"avx512_bf16", "amx_bf16"} & set(caps.cpu_flags):
        assert not caps.bf16, "native bf16 reported on an x86 CPU without avx512_bf16 / amx_bf16"
    if caps.bf16:
        assert caps.onednn


def test_forcing_is_scoped_and_nests():
    real = capability.detect()
    with capability.forced(bf16=not real.bf16) as outer:
        assert capability.capabilities() is outer and outer.bf16 is not real.bf16
        with capability.forced(onednn=False):
            assert capability.capabilities().onednn is False
            assert capability.capabilities().bf16 is not real.bf16  # inherits the outer answer
        assert capability.capabilities() is outer
    assert capability.capabilities() == real
    with pytest.raises(ValueError, match="oneDNN"), capability.forced(onednn=False):
        capability.require_onednn("x")
    with capability.forced(bf16=True):
        capability.require_bf16("x")  # no error when the answer is yes
