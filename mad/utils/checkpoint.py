"""Checkpoints: atomic ``torch.save`` and safe loading (``weights_only=True``: tensors and plain values only)."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import torch

from mad.utils.io import atomic_write


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Write ``payload`` (state dicts, tensors, numbers, strings, nested dicts / lists) atomically."""
    buffer = io.BytesIO()
    torch.save(payload, buffer)  # serialise first: a failure here leaves no temporary file behind
    return atomic_write(path, lambda f: f.write(buffer.getbuffer()))


def load_checkpoint(path: str | os.PathLike, map_location: torch.device | str = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`; clear errors for a missing or unreadable file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} not found")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:
        raise ValueError(f"{str(path)!r} is not a readable checkpoint: {error}") from error
    if not isinstance(payload, dict) or "kind" not in payload:
        raise ValueError(f"{str(path)!r} is not a MAD checkpoint (no 'kind' field)")
    return payload


def rng_state() -> dict[str, Any]:
    """The global torch RNG state (CPU and, if present, CUDA)."""
    state = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
