"""A classical occupancy reference for the world model: depth hits fused over the episode with the true poses.

Per env, every pixel with a return gives its hit point and the point one voxel further along the ray (obstacles
are solid behind their surface); both are kept in the world frame, on a lattice of ``voxel_size / 8`` (so that a
surface seen again adds nothing), for the whole episode. ``fusion_no_ground`` marks the voxels of the current
local grid that hold a kept point; ``fusion`` adds the ground plane: every voxel whose centre lies at or below the
lowest hit seen so far (the lowest hits are the ground's). Scored like the model (occupancy inside the true
visibility map), these are the references a learnt map must beat: it sees the same depth images but not the
poses.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from mad.sim.camera import Camera
from mad.sim.gridmap import Grid
from mad.sim.visibility_history import restart_update

LATTICE = 8  # kept points per voxel side
REFERENCE_MAPS = ("fusion", "fusion_no_ground")  # the maps of HitFusion.update (observation keys in the env)


class HitFusion:
    """Episode-long fusion of depth hits per env (module docstring); ``reset(ids)`` starts new episodes."""

    def __init__(self, grid: Grid, n_envs: int):
        self.grid = grid
        self.step = grid.voxel_size / LATTICE
        self.points: list[Tensor] = [torch.zeros(0, 3, dtype=torch.long, device=grid.device)] * n_envs
        self.lowest = torch.full((n_envs,), math.inf, dtype=torch.float64, device=grid.device)

    def restart(self, restart: Tensor, *frame) -> dict[str, Tensor]:
        return restart_update(self, restart, *frame)

    def reset(self, ids: Tensor) -> None:
        for env in ids.tolist():
            self.points[env] = self.points[env][:0]
        self.lowest[ids] = math.inf

    def state_dict(self) -> dict:
        return {"points": [points.clone() for points in self.points], "lowest": self.lowest.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.points = list(state["points"])
        self.lowest.copy_(state["lowest"])

    @torch.no_grad()
    def update(
        self, depth, camera: Camera, camera_origin, camera_rotation, position, rotation, ids=None
    ) -> dict[str, Tensor]:
        """Add the frame's hits and return ``{"fusion": grounded, "fusion_no_ground": fused}`` [k, V] bool in the
        local frame of ``position`` / ``rotation`` for the envs ``ids`` (all when None)."""
        envs = list(range(len(self.points))) if ids is None else ids.tolist()
        k, max_range = depth.shape[0], float(camera.cfg.max_range)
        d = depth.reshape(k, -1).double()
        hit = torch.isfinite(d) & (d >= 0) & (d < max_range)  # [k, P]
        directions = torch.einsum("nij,pj->npi", camera_rotation.double(), camera.pixel_directions.double())
        points = camera_origin.double()[:, None] + d.nan_to_num(0.0)[..., None] * directions  # [k, P, 3]
        behind = points + self.grid.voxel_size * directions / directions.norm(dim=-1, keepdim=True)
        lowest = torch.where(hit, points[..., 2], math.inf).amin(-1)
        fused = torch.zeros(k, self.grid.n_voxels, dtype=torch.bool, device=depth.device)
        ground = torch.zeros_like(fused)
        centres_z = self.grid.centers[:, 2].double()
        for row, env in enumerate(envs):
            new = torch.cat([points[row][hit[row]], behind[row][hit[row]]])
            kept = torch.cat([self.points[env], torch.round(new / self.step).long()])
            self.points[env] = kept = torch.unique(kept, dim=0)
            self.lowest[env] = torch.minimum(self.lowest[env], lowest[row])
            local = (kept.double() * self.step - position[row].double()) @ rotation[row].double()  # R^T (x - p)
            index, inside = self.grid.voxel_of(local)
            fused[row, index[inside]] = True
            ground[row] = (centres_z + position[row, 2].double() <= self.lowest[env]) & self.lowest[env].isfinite()
        return {"fusion": fused | ground, "fusion_no_ground": fused}
