"""Compute precision: ``auto`` follows the hardware, explicit choices are honoured (bfloat16 with a warning where
it is emulated), and the autocast region does what the choice says."""

import sys
from pathlib import Path

import pytest
import torch

from mad.models import precision


@pytest.mark.parametrize("native", [True, False])
def test_auto_follows_the_hardware_and_explicit_choices_are_honoured(monkeypatch, native):
    monkeypatch.setattr(precision, "native_bfloat16", lambda device_type: native)
    precision._warn_slow.cache_clear()
    assert precision.uses_bfloat16("auto", "cpu") is native
    assert precision.uses_bfloat16("float32", "cpu") is False
    if native:
        assert precision.uses_bfloat16("bfloat16", "cpu") is True
    else:
        with pytest.warns(RuntimeWarning, match="precision=auto"):
            assert precision.uses_bfloat16("bfloat16", "cpu") is True
    a, b = torch.randn(4, 8), torch.randn(8, 3)
    with precision.autocast("auto", "cpu"):
        product = a @ b
    assert product.dtype == (torch.bfloat16 if native else torch.float32)
    with precision.autocast("float32", "cpu"):
        assert (a @ b).dtype == torch.float32


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/cpuinfo")
def test_native_bfloat16_on_this_cpu_agrees_with_its_instruction_set():
    """The oracle is the kernel's list of CPU flags: bfloat16 instructions (AMX or AVX-512 BF16) mean native; a CPU
    without AVX-512 has no fast bfloat16 path."""
    flags = set()
    for line in Path("/proc/cpuinfo").read_text().splitlines():
        if line.startswith("flags"):
            flags = set(line.split(":", 1)[1].split())
            break
    if not flags:
        pytest.skip("no CPU flags in /proc/cpuinfo")
    native = precision.native_bfloat16("cpu")
    if flags & {"amx_bf16", "avx512_bf16"}:
        assert native
    if "avx512f" not in flags:
        assert not native
