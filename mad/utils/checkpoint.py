"""Checkpoints: atomic ``torch.save`` and safe loading (``weights_only=True``: tensors and plain values only)."""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Any

import torch

from mad.utils.io import atomic_write

REPOSITORY = Path(__file__).resolve().parents[2]  # where pretrained/ lies in a source checkout


def checkpoint_path(path: str | os.PathLike) -> Path:
    """``path`` as given, or, where it is relative and absent from the working directory, the same path under the
    repository root: presets name the shipped checkpoints as ``pretrained/NAME.pt`` and work from any directory."""
    path = Path(path)
    if not path.is_file() and not path.is_absolute() and (REPOSITORY / path).is_file():
        return REPOSITORY / path
    return path


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    """Write ``payload`` (state dicts, tensors, numbers, strings, nested dicts / lists) atomically."""
    buffer = io.BytesIO()
    torch.save(payload, buffer)  # serialise first: a failure here leaves no temporary file behind
    return atomic_write(path, lambda f: f.write(buffer.getbuffer()))


def load_checkpoint(
    path: str | os.PathLike, map_location: torch.device | str = "cpu", resumable: bool = False
) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`; clear errors for a missing or unreadable file, and
    for a slim one (:func:`slim_checkpoint`) where ``resumable`` training state is needed."""
    path = checkpoint_path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} not found (nor under the repository root {REPOSITORY})")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:
        raise ValueError(f"{str(path)!r} is not a readable checkpoint: {error}") from error
    if not isinstance(payload, dict) or "kind" not in payload:
        raise ValueError(f"{str(path)!r} is not a MAD checkpoint (no 'kind' field)")
    if resumable and payload.get("slim", False):
        raise ValueError(
            f"{str(path)!r} is a slim (weights-only) checkpoint without optimiser and RNG state; it evaluates and "
            "exports but cannot resume training"
        )
    return payload


TRAINING_STATE = (
    *("optimizer", "optimizers", "agent_optimizer", "rng", "generator", "pending_metrics"),
    *("env_state", "collector_state", "episode_stats", "acting_state"),  # what an exact resume goes on from
    *("replay_cursor", "mad_replay_cursor"),
)


def slim_checkpoint(payload: dict[str, Any], half: bool = False) -> dict[str, Any]:
    """A weights-only copy of a trainer checkpoint for shipping: the :data:`TRAINING_STATE` entries are dropped at
    every level and, with ``half``, floating-point tensors are stored as float16 (``load_state_dict`` casts them
    back into the float32 modules). Loaders read it like the full checkpoint; resuming refuses it."""

    def strip(value: Any) -> Any:
        if isinstance(value, dict):
            return {key: strip(item) for key, item in value.items() if key not in TRAINING_STATE}
        if half and isinstance(value, torch.Tensor) and value.is_floating_point():
            return value.half()
        return value

    return {**strip(payload), "slim": True}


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
