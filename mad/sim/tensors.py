"""Batch helpers for dataclasses of tensors whose leading dimension is the env: select, overwrite, copy."""

from __future__ import annotations

import dataclasses
from typing import TypeVar

import torch
from torch import Tensor

T = TypeVar("T")


def take(batch: T, env_ids: Tensor) -> T:
    """The sub-batch of rows ``env_ids`` of a (nested) dataclass of tensors."""
    if isinstance(batch, Tensor):
        return batch[env_ids]
    return dataclasses.replace(
        batch, **{f.name: take(getattr(batch, f.name), env_ids) for f in dataclasses.fields(batch)}
    )


def put(batch: T, env_ids: Tensor, rows: T) -> None:
    """Overwrite rows ``env_ids`` of ``batch`` in place with ``rows`` (same structure)."""
    for f in dataclasses.fields(batch):
        value, new = getattr(batch, f.name), getattr(rows, f.name)
        if isinstance(value, Tensor):
            value[env_ids] = new
        else:
            put(value, env_ids, new)


def clone(batch: T) -> T:
    """A deep copy (new storage, autograd history kept)."""
    if isinstance(batch, Tensor):
        return batch.clone()
    return dataclasses.replace(batch, **{f.name: clone(getattr(batch, f.name)) for f in dataclasses.fields(batch)})


def to(batch: T, device: torch.device | str) -> T:
    if isinstance(batch, Tensor):
        return batch.to(device)
    return dataclasses.replace(batch, **{f.name: to(getattr(batch, f.name), device) for f in dataclasses.fields(batch)})


def cat(first: T, second: T) -> T:
    """Rows of ``first`` followed by rows of ``second``."""
    if isinstance(first, Tensor):
        return torch.cat([first, second])
    fields = dataclasses.fields(first)
    return dataclasses.replace(first, **{f.name: cat(getattr(first, f.name), getattr(second, f.name)) for f in fields})
