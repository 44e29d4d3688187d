"""Data-parallel training on ``torch.distributed``: the process group of a ``torchrun`` launch, and the few
collectives the learners need.

Every learner runs the same code on one process or on ``torchrun --nproc_per_node=N`` ranks. Each rank steps its own
slice of the envs (``env.n_envs / N`` of them, seeded apart: :meth:`World.local_env`) and samples its own share of
each batch; before every optimiser step the gradients are averaged over the ranks (:func:`optimizer_step`), so the
ranks hold identical parameters throughout and an update equals the single-process update on the whole batch
(for losses that are means over the batch). One flat all-reduce per step rather than ``DistributedDataParallel``:
the Dreamers' world model and actor-critic take several optimiser steps through one backward graph, and one
mechanism for all six learners keeps them alike; at these network sizes (< 10 M parameters) the overlap of
communication with the backward pass that DDP buys is not worth a second code path. On one process every helper
here is the identity, so nothing changes for the common case.

Backend: ``nccl`` when the env device is CUDA, ``gloo`` otherwise; rank ``r`` of a CUDA run uses ``cuda:LOCAL_RANK``.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn

from mad.config import ConfigError

SEED_STRIDE = 1_000_003  # rank r seeds its envs and samplers with seed + r * SEED_STRIDE (prime: no overlap with
# the +1000 / +2000 / +10007 offsets of the held-out and validation scenes)


@dataclass(frozen=True)
class World:
    """Where this process stands in the launch: ``rank`` of ``size`` (1 without ``torchrun``)."""

    rank: int = 0
    size: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        """Rank 0: the one that logs, evaluates and writes checkpoints."""
        return self.rank == 0

    @property
    def parallel(self) -> bool:
        return self.size > 1

    def seed(self, base: int) -> int:
        """This rank's seed for a stream seeded ``base`` on one process (rank 0 keeps ``base``)."""
        return base + self.rank * SEED_STRIDE

    def diverge_rng(self, seed: int) -> None:
        """Reseed the global torch RNG of every rank but 0 with its own seed (call after the networks are built
        alike; rank 0 keeps the single-process stream, so a 1-rank launch is the plain run)."""
        if self.rank:
            torch.manual_seed(self.seed(seed))

    def device(self, device: str) -> str:
        """This rank's device for the configured ``device`` (``cuda`` -> ``cuda:LOCAL_RANK`` on several ranks)."""
        if self.parallel and device == "cuda":
            return f"cuda:{self.local_rank}"
        return device

    def share(self, field: str, total: int) -> int:
        """This rank's share of a quantity configured for the whole run (envs, batch rows); it must divide."""
        if total % self.size:
            raise ConfigError(f"{field}={total} must be a multiple of the world size {self.size} (torchrun ranks)")
        return total // self.size

    def local_env(self, env_cfg):
        """The env config of this rank: its share of ``n_envs``, its own seed, its device."""
        return dataclasses.replace(
            env_cfg,
            n_envs=self.share("env.n_envs", env_cfg.n_envs),
            seed=self.seed(env_cfg.seed),
            device=self.device(env_cfg.device),
        )

    def agree(self, flag: bool) -> bool:
        """Rank 0's ``flag`` on every rank (time limits, checkpoint cadence, stop requests: one rank decides, so the
        ranks leave loops and enter collectives together)."""
        if not self.parallel:
            return flag
        value = torch.tensor([float(flag)], device=_collective_device())
        dist.broadcast(value, 0)
        return bool(value.item())

    def barrier(self) -> None:
        if self.parallel:
            dist.barrier()

    def gather(self, value: Any) -> list[Any] | None:
        """Every rank's picklable ``value`` on rank 0 (in rank order), None elsewhere."""
        if not self.parallel:
            return [value]
        out = [None] * self.size if self.main else None
        dist.gather_object(value, out, dst=0)
        return out


SINGLE = World()  # one process: no torchrun launch


def init_world(device: str = "cpu") -> World:
    """The :class:`World` of this process, joining the process group when ``torchrun`` launched several ranks
    (``WORLD_SIZE`` > 1); ``device`` (the env device) picks the backend."""
    size = int(os.environ.get("WORLD_SIZE", "1"))
    if size == 1:
        return SINGLE
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if not dist.is_initialized():
        cuda = device.startswith("cuda")
        if cuda:
            torch.cuda.set_device(local_rank)
        dist.init_process_group("nccl" if cuda else "gloo")
    return World(dist.get_rank(), dist.get_world_size(), local_rank)


def _active() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def _collective_device() -> torch.device:
    """Where collectives' tensors live: the current CUDA device under nccl, the CPU under gloo."""
    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def average_gradients(parameters: Iterable[nn.Parameter]) -> None:
    """Average the gradients of ``parameters`` over the ranks in one flat all-reduce (no-op on one process).
    Parameters without a gradient are skipped; the ranks run the same code, so they skip the same ones."""
    if not _active():
        return
    grads = [p.grad for p in parameters if p.grad is not None]
    if not grads:
        return
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat.div_(dist.get_world_size())
    offset = 0
    for grad in grads:
        grad.copy_(flat[offset : offset + grad.numel()].view_as(grad))
        offset += grad.numel()


def optimizer_step(optimizer: torch.optim.Optimizer, parameters: Iterable[nn.Parameter], max_norm: float) -> Tensor:
    """The learners' one way to apply gradients: average them over the ranks, clip their global norm to
    ``max_norm``, step ``optimizer``; returns the norm before clipping."""
    parameters = list(parameters)
    average_gradients(parameters)
    norm = nn.utils.clip_grad_norm_(parameters, max_norm)
    optimizer.step()
    return norm


def all_mean(x: Tensor) -> Tensor:
    """The mean of ``x`` over all its elements on all ranks (equal-sized shares: the mean of the whole batch)."""
    mean = x.mean()
    if not _active():
        return mean
    mean = mean.clone()
    dist.all_reduce(mean)
    return mean / dist.get_world_size()


def all_moments(x: Tensor) -> tuple[Tensor, Tensor, Tensor | int]:
    """Mean, biased variance and element count of ``x`` over all ranks (no gradient across ranks)."""
    if not _active():
        return x.mean(), x.var(unbiased=False), x.numel()
    count = torch.tensor(float(x.numel()), device=x.device)
    sums = torch.stack([x.sum(), x.square().sum(), count]).detach()
    dist.all_reduce(sums)
    mean = sums[0] / sums[2]
    return mean, (sums[1] / sums[2] - mean.square()).clamp_min(0.0), sums[2]


def standardise(x: Tensor, eps: float = 1e-8) -> Tensor:
    """``(x - mean) / (std + eps)`` with the mean and unbiased standard deviation of ``x`` over all ranks
    (per-minibatch advantage normalisation that does not depend on how the batch is split)."""
    if not _active():
        return (x - x.mean()) / (x.std() + eps)
    mean, var, count = all_moments(x)
    return (x - mean) / ((var * count / (count - 1)).sqrt() + eps)


def all_concat(x: Tensor) -> Tensor:
    """``x`` [N, ...] of every rank concatenated along dim 0 in rank order (equal shapes on all ranks)."""
    if not _active():
        return x
    parts = [torch.empty_like(x) for _ in range(dist.get_world_size())]
    dist.all_gather(parts, x.contiguous())
    return torch.cat(parts)


def broadcast_modules(*modules: nn.Module) -> None:
    """Rank 0's parameters and buffers on every rank (after building or loading: the ranks start equal)."""
    if not _active():
        return
    for module in modules:
        for tensor in [*module.parameters(), *module.buffers()]:
            with torch.no_grad():
                dist.broadcast(tensor.data, 0)


def shutdown() -> None:
    """Leave the process group (end of a ``torchrun`` command)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
