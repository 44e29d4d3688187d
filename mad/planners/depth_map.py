"""A world-frame clearance map built from depth frames and odometry alone (the depth-only planner's world).

Per env, a voxel grid of side ``voxel`` covers the arena box (the geofence a real planner is given) plus a margin.
Every depth pixel with a return within the camera's range gives a hit point in the world frame (the camera pose
from the true odometry); the first hit that falls in a voxel marks it occupied and lowers the clearance of every
voxel within ``reach`` to the distance between the two voxel centres, less half a voxel diagonal ``h`` (the hit
and the query point may each lie anywhere in their voxels, and only a voxel's first hit counts: the value lies
between the distance to the nearest hit less ``3 h`` and that distance plus ``h``). Voxels no hit came within
``reach`` of read ``reach``: unseen space counts as free, as in EGO-Planner's optimistic local map.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from mad.config import check_range
from mad.sim.camera import Camera

PAD = 1.0  # m of map beyond the arena box on every side


class DepthClearanceMap:
    """Clearance to the nearest depth hit seen this episode, per env (module docstring)."""

    def __init__(self, arena_low: Tensor, arena_high: Tensor, voxel: float, reach: float) -> None:
        check_range("planner.voxel", voxel, 0.02, 2.0)
        check_range("planner.reach", reach, voxel, 20.0)
        self.voxel, self.reach = voxel, reach
        self.device = arena_low.device
        self.origin = arena_low - PAD  # [n, 3] world position of the grid's low corner
        extent = (arena_high - arena_low).amax(0) + 2 * PAD
        self.shape = tuple(math.ceil(float(e) / voxel) for e in extent)  # (X, Y, Z), shared by every env
        n = arena_low.shape[0]
        self.clearance = torch.full((n, math.prod(self.shape)), reach, device=self.device)
        self.occupied = torch.zeros(n, math.prod(self.shape), dtype=torch.bool, device=self.device)
        span = math.ceil(reach / voxel)
        steps = torch.arange(-span, span + 1, device=self.device)
        offsets = torch.cartesian_prod(steps, steps, steps)  # [O, 3] voxel offsets
        distance = offsets.float().norm(dim=-1) * voxel - 0.5 * math.sqrt(3.0) * voxel
        keep = distance < reach
        self.offsets, self.offset_distance = offsets[keep], distance[keep].clamp_min(0.0)  # [O, 3], [O]
        self.strides = torch.tensor([self.shape[1] * self.shape[2], self.shape[2], 1], device=self.device)

    def reset(self, ids: Tensor, arena_low: Tensor) -> None:
        """Empty the maps of envs ``ids`` for new episodes whose arenas start at ``arena_low`` [k, 3]."""
        self.clearance[ids] = self.reach
        self.occupied[ids] = False
        self.origin[ids] = arena_low - PAD

    def _index(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """Integer voxel coordinates [n, P, 3] of world points [n, P, 3] and whether they lie in the grid [n, P]."""
        cell = torch.floor((points - self.origin[:, None]) / self.voxel).long()
        size = torch.tensor(self.shape, device=self.device)
        return cell, ((cell >= 0) & (cell < size)).all(-1)

    @torch.no_grad()
    def insert(self, depth: Tensor, camera: Camera, origin: Tensor, rotation: Tensor) -> None:
        """Add the returns of depth frames [n, H, W] seen from camera poses (origin [n, 3], world_from_camera
        [n, 3, 3])."""
        n, voxels = depth.shape[0], self.occupied.shape[1]
        d = depth.reshape(n, -1)
        points = origin[:, None] + d[..., None] * torch.einsum("nij,pj->npi", rotation, camera.pixel_directions)
        cell, inside = self._index(points)
        flat = (cell * self.strides).sum(-1).clamp(0, voxels - 1)  # [n, P]
        fresh = (d < camera.cfg.max_range) & inside & ~self.occupied.gather(1, flat)
        if not fresh.any():
            return
        rows = torch.arange(n, device=self.device)[:, None].expand_as(flat)
        key = torch.unique(rows[fresh] * voxels + flat[fresh])  # one entry per newly occupied voxel
        env, voxel = key // voxels, key % voxels
        self.occupied[env, voxel] = True
        _, y, z = self.shape
        cell = torch.stack([voxel // (y * z), (voxel // z) % y, voxel % z], -1)
        around = cell[:, None] + self.offsets  # [m, O, 3]
        valid = ((around >= 0) & (around < torch.tensor(self.shape, device=self.device))).all(-1)
        target = env[:, None] * voxels + (around * self.strides).sum(-1)
        distance = self.offset_distance.expand_as(target)
        self.clearance.view(-1).scatter_reduce_(0, target[valid], distance[valid], reduce="amin")

    def query(self, points: Tensor) -> Tensor:
        """Clearance (m, at most ``reach``) at world points [n, P, 3]: [n, P]; ``reach`` outside the grid."""
        cell, inside = self._index(points)
        flat = (cell * self.strides).sum(-1).clamp(0, self.clearance.shape[1] - 1)
        value = self.clearance.gather(1, flat)
        return torch.where(inside, value, self.reach)
