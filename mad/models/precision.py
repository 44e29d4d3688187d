"""Compute precision of the networks' forward passes: ``float32``, ``bfloat16`` (autocast; DreamerV3's compute
dtype) or ``auto`` (bfloat16 where the hardware multiplies it natively, float32 elsewhere).

bfloat16 pays only on hardware with native bfloat16 matrix units: a 256 x 512 x 768 product takes 2.9 ms in
float32 and 0.37 ms in bfloat16 on a CPU with AMX, but 4.6 ms and 165 ms on an AVX2-only CPU (no bfloat16
instructions). ``auto`` picks per device.
"""

from __future__ import annotations

import functools
import warnings

import torch

PRECISIONS = ("float32", "bfloat16", "auto")


@functools.cache
def native_bfloat16(device_type: str) -> bool:
    """Whether bfloat16 matrix products run natively on this machine's ``device_type`` ("cpu" or "cuda")."""
    if device_type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device_type == "cpu":
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return False


def uses_bfloat16(precision: str, device_type: str) -> bool:
    """Whether ``precision`` runs the passes on ``device_type`` under bfloat16 autocast. An explicit
    ``bfloat16`` on hardware without native support is honoured, with a warning (it is many times slower)."""
    if precision == "auto":
        return native_bfloat16(device_type)
    if precision == "bfloat16" and not native_bfloat16(device_type):
        _warn_slow(device_type)
    return precision == "bfloat16"


@functools.cache
def _warn_slow(device_type: str) -> None:
    warnings.warn(
        f"precision=bfloat16 on a {device_type} without native bfloat16 matrix products: emulated, many times "
        "slower than float32 (use precision=auto or float32)",
        RuntimeWarning,
        stacklevel=3,
    )


def autocast(precision: str, device_type: str):
    """The autocast region for ``precision`` on ``device_type`` (a no-op context in float32)."""
    return torch.autocast(device_type, torch.bfloat16, enabled=uses_bfloat16(precision, device_type))
