"""Batch helpers for dataclasses of tensors whose leading dimension is the env: select, overwrite, merge, copy."""

from __future__ import annotations

import dataclasses
from typing import TypeVar

import torch
from torch import Tensor

T = TypeVar("T")


def take(batch: T, env_ids: Tensor) -> T:
    """The sub-batch of rows ``env_ids`` of a (nested) dataclass of tensors (``None`` fields stay ``None``)."""
    if batch is None:
        return None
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
        elif value is not None:
            put(value, env_ids, new)


def where(condition: Tensor, new: T, old: T) -> T:
    """Rows of ``new`` where ``condition`` [n] bool holds, of ``old`` elsewhere (same structure): an overwrite of
    rows in fixed shapes, out of place (autograd history of the kept rows stays)."""
    if old is None:
        return None
    if isinstance(old, Tensor):
        return torch.where(condition.view(-1, *[1] * (old.dim() - 1)), new, old)
    fields = dataclasses.fields(old)
    return dataclasses.replace(
        old, **{f.name: where(condition, getattr(new, f.name), getattr(old, f.name)) for f in fields}
    )


def clone(batch: T) -> T:
    """A deep copy (new storage, autograd history kept)."""
    if batch is None:
        return None
    if isinstance(batch, Tensor):
        return batch.clone()
    return dataclasses.replace(batch, **{f.name: clone(getattr(batch, f.name)) for f in dataclasses.fields(batch)})


def to(batch: T, device: torch.device | str) -> T:
    if batch is None:
        return None
    if isinstance(batch, Tensor):
        return batch.to(device)
    return dataclasses.replace(batch, **{f.name: to(getattr(batch, f.name), device) for f in dataclasses.fields(batch)})


def cast(batch: T, dtype: torch.dtype) -> T:
    """A copy with every floating-point tensor in ``dtype`` (integer and bool tensors kept)."""
    if batch is None:
        return None
    if isinstance(batch, Tensor):
        return batch.to(dtype) if batch.is_floating_point() else batch
    fields = dataclasses.fields(batch)
    return dataclasses.replace(batch, **{f.name: cast(getattr(batch, f.name), dtype) for f in fields})


def cat(first: T, second: T) -> T:
    """Rows of ``first`` followed by rows of ``second``."""
    if first is None:
        return None
    if isinstance(first, Tensor):
        return torch.cat([first, second])
    fields = dataclasses.fields(first)
    return dataclasses.replace(first, **{f.name: cat(getattr(first, f.name), getattr(second, f.name)) for f in fields})


def state(batch):
    """A detached copy of a (nested) dataclass of tensors as nested dicts: what a weights-only checkpoint holds."""
    if batch is None:
        return None
    if isinstance(batch, Tensor):
        return batch.detach().clone()
    return {f.name: state(getattr(batch, f.name)) for f in dataclasses.fields(batch)}


def from_state(template: T, saved) -> T:
    """The batch :func:`state` saved, rebuilt in the dataclass structure of ``template`` (``None`` stays ``None``)."""
    if saved is None:
        return None
    if isinstance(template, Tensor):
        return saved
    fields = dataclasses.fields(template)
    return dataclasses.replace(
        template, **{f.name: from_state(getattr(template, f.name), saved[f.name]) for f in fields}
    )
