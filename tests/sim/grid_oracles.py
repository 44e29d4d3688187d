"""Oracles shared by the grid-map tests: plain float64 geometry that shares no code with :mod:`mad.sim`."""

from __future__ import annotations

import math

import torch

from mad.sim.gridmap import GridConfig

F64 = torch.float64


def voxel_centres(cfg: GridConfig) -> torch.Tensor:
    """[V, 3] float64 centres in the documented flat order, built with plain Python loops."""
    x, y, z = cfg.shape
    out = []
    for ix in range(x):
        for iy in range(y):
            for iz in range(z):
                out.append(
                    [
                        cfg.x_range[0] + (ix + 0.5) * cfg.voxel_size,
                        cfg.y_range[0] + (iy + 0.5) * cfg.voxel_size,
                        cfg.z_range[0] + (iz + 0.5) * cfg.voxel_size,
                    ]
                )
    return torch.tensor(out, dtype=F64)


def segment_box(start, end, low, high):
    """Whether segments start [3] (or one start per segment, [R, 3]) -> end [R, 3] meet the closed boxes
    [low, high] [V, 3]: [R, V] (float64)."""
    s = start.reshape(-1, 1, 3)  # [1 or R, 1, 3]
    d = end[:, None, :] - s  # [R, 1, 3]
    flat = d.abs() < 1e-300
    t_a = (low[None] - s) / d
    t_b = (high[None] - s) / d
    inside = (s >= low[None]) & (s <= high[None])
    enter = torch.where(flat, torch.where(inside, -math.inf, math.inf), torch.minimum(t_a, t_b))
    leave = torch.where(flat, torch.where(inside, math.inf, -math.inf), torch.maximum(t_a, t_b))
    return enter.amax(-1).clamp_min(0.0) <= leave.amin(-1).clamp_max(1.0)
