"""Pinhole depth camera: exact analytic ray casting against the scene's primitives, with range and frustum culling.

Camera frame: x forward (optical axis), y left, z up (the body axes when the mount is level). Pixel (row i, col j)
has its centre at image coordinates ``(u, v) = (j + 0.5, i + 0.5)`` and looks along
``(1, -(u - cx) / fx, -(v - cy) / fy)`` in the camera frame. Directions have a unit forward component, so the ray
parameter of a hit *is* its metric z-depth. The OpenCV optical frame (x right, y down, z forward) relates to it by
``p_optical = (-y, -z, x)``; :attr:`Camera.intrinsic_matrix` is the usual ``K`` in that frame.

Output: ``depth`` [n, H, W] in metres; pixels with no return within ``max_range`` (z-depth) read exactly
``max_range`` (``NO_RETURN`` convention: ``depth >= max_range`` means "nothing seen"). Rendering is not
differentiable (it runs without autograd): gradients for SHAC flow through the dynamics and the reward.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from mad.config import check_range
from mad.sim.frames import DEG, euler_to_matrix
from mad.sim.geometry import ground_ray_hit
from mad.sim.scene import Scene


@dataclass
class CameraConfig:
    height: int = 18  # pixels
    width: int = 32  # pixels
    hfov_deg: float = 87.0  # RealSense D435i depth field of view
    vfov_deg: float = 58.0
    max_range: float = 5.0  # z-depth limit (m)
    mount_offset: tuple[float, float, float] = (0.2, 0.0, 0.05)  # camera centre in the body frame (m)
    mount_pitch_deg: float = 0.0  # nominal mount pitch, positive = looking down
    jitter_deg: tuple[float, float, float] = (3.0, 5.0, 3.0)  # per-episode uniform +- (roll, pitch, yaw)

    def __post_init__(self) -> None:
        check_range("camera.height", self.height, 1, 1024)
        check_range("camera.width", self.width, 1, 1024)
        check_range("camera.hfov_deg", self.hfov_deg, 1.0, 170.0)
        check_range("camera.vfov_deg", self.vfov_deg, 1.0, 170.0)
        check_range("camera.max_range", self.max_range, 0.1, 100.0)
        check_range("camera.mount_pitch_deg", self.mount_pitch_deg, -90.0, 90.0)
        for i, jitter in enumerate(self.jitter_deg):
            check_range(f"camera.jitter_deg[{i}]", jitter, 0.0, 45.0)


class Camera:
    """Intrinsics, pixel rays and the batched renderer for one camera model."""

    def __init__(self, cfg: CameraConfig, device: torch.device | str = "cpu") -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        self.fx = (cfg.width / 2) / math.tan(cfg.hfov_deg * DEG / 2)
        self.fy = (cfg.height / 2) / math.tan(cfg.vfov_deg * DEG / 2)
        self.cx, self.cy = cfg.width / 2, cfg.height / 2
        v, u = torch.meshgrid(
            torch.arange(cfg.height, device=self.device) + 0.5, torch.arange(cfg.width, device=self.device) + 0.5,
            indexing="ij",
        )
        # [H*W, 3] camera-frame directions with unit forward component, row-major over (row, col)
        self.pixel_directions = torch.stack(
            [torch.ones_like(u), -(u - self.cx) / self.fx, -(v - self.cy) / self.fy], -1
        ).reshape(-1, 3)
        self.max_ray_length = cfg.max_range * float(self.pixel_directions.norm(dim=-1).max())
        # Inward side-plane normals of the frustum in the camera frame (through the origin).
        tan_h, tan_v = (cfg.width / 2) / self.fx, (cfg.height / 2) / self.fy
        normals = torch.tensor(
            [[tan_h, -1.0, 0.0], [tan_h, 1.0, 0.0], [tan_v, 0.0, -1.0], [tan_v, 0.0, 1.0]], device=self.device
        )
        self.frustum_normals = normals / normals.norm(dim=-1, keepdim=True)  # [4, 3]

    @property
    def intrinsic_matrix(self) -> Tensor:
        """OpenCV ``K`` (optical frame: x right, y down, z forward)."""
        return torch.tensor([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def sample_mount(self, n: int, generator: torch.Generator) -> Tensor:
        """Per-env ``body_from_camera`` rotations [n, 3, 3]: nominal pitch plus uniform jitter."""
        jitter = torch.tensor(self.cfg.jitter_deg, device=self.device) * DEG
        noise = (2 * torch.rand(n, 3, generator=generator, device=self.device) - 1) * jitter
        return euler_to_matrix(noise[:, 0], self.cfg.mount_pitch_deg * DEG + noise[:, 1], noise[:, 2])

    def pose(self, body_position: Tensor, body_rotation: Tensor, mount_rotation: Tensor) -> tuple[Tensor, Tensor]:
        """Camera origin [n, 3] and ``world_from_camera`` rotation [n, 3, 3]."""
        offset = torch.tensor(self.cfg.mount_offset, device=body_position.device, dtype=body_position.dtype)
        origin = body_position + body_rotation @ offset
        return origin, body_rotation @ mount_rotation

    @torch.no_grad()
    def render(self, scene: Scene, origin: Tensor, rotation: Tensor) -> Tensor:
        """Z-depth images [n, H, W] seen from camera poses (origin [n, 3], world_from_camera [n, 3, 3])."""
        directions = torch.einsum("ij,nkj->nik", self.pixel_directions, rotation)  # [n, R, 3] world frame
        t = ground_ray_hit(origin, directions, scene.ground_height)
        for family in scene.families:
            if family.count == 0:
                continue
            candidates = self._visible(family, origin, rotation)
            k = int(candidates.sum(-1).max())
            if k == 0:
                continue
            order = torch.argsort(candidates.to(torch.int8), dim=1, descending=True, stable=True)[:, :k]
            subset = family.gather(order, torch.gather(candidates, 1, order))
            t = torch.minimum(t, subset.ray_hit(origin, directions).amin(-1))
        depth = torch.where(t < self.cfg.max_range, t, self.cfg.max_range)
        return depth.reshape(-1, self.cfg.height, self.cfg.width)

    def _visible(self, family, origin: Tensor, rotation: Tensor) -> Tensor:
        """Conservative mask [n, K] of entries that may be hit: within ray reach and touching the frustum."""
        reach = self.max_ray_length
        near = family.sdf(origin[:, None])[:, 0] <= reach  # exact distance; padding is inf
        center, radius = family.culling_sphere(origin, reach)
        local = torch.einsum("nkc,ncj->nkj", center - origin[:, None], rotation)  # camera-frame centres
        inside_planes = (local @ self.frustum_normals.T >= -radius[..., None]).all(-1)
        in_front = local[..., 0] >= -radius
        return near & inside_planes & in_front & family.mask
