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
from mad.sim.geometry import INF, ground_ray_hit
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

    def __init__(
        self,
        cfg: CameraConfig,
        device: torch.device | str = "cpu",
        tile_shape: tuple[int, int] = (6, 8),
        compile: bool = False,
        sync_free: bool = False,
    ) -> None:
        self.cfg = cfg
        self.device = torch.device(device)
        # Cast every pixel against every obstacle (fixed shapes, for GPUs) instead of culling (the culled pairs'
        # count is read on the host).
        self.sync_free = sync_free
        self.fx = (cfg.width / 2) / math.tan(cfg.hfov_deg * DEG / 2)
        self.fy = (cfg.height / 2) / math.tan(cfg.vfov_deg * DEG / 2)
        self.cx, self.cy = cfg.width / 2, cfg.height / 2
        v, u = torch.meshgrid(
            torch.arange(cfg.height, device=self.device) + 0.5,
            torch.arange(cfg.width, device=self.device) + 0.5,
            indexing="ij",
        )
        # [H*W, 3] camera-frame directions with unit forward component, row-major over (row, col)
        self.pixel_directions = torch.stack(
            [torch.ones_like(u), -(u - self.cx) / self.fx, -(v - self.cy) / self.fy], -1
        ).reshape(-1, 3)
        self.mount_offset = torch.tensor(cfg.mount_offset, device=self.device)  # body frame (m)
        self.max_ray_length = cfg.max_range * float(self.pixel_directions.norm(dim=-1).max())
        self._build_tiles(*tile_shape)
        # Optional torch.compile of the two fused stages (same numbers, several times faster on CPU and CUDA).
        self._bounds = torch.compile(self._image_bounds) if compile else self._image_bounds
        self._hit = torch.compile(self._tile_hits) if compile else self._tile_hits

    def _build_tiles(self, tile_rows: int, tile_cols: int) -> None:
        """Split the image into tiles; partial edge tiles repeat their last pixel (harmless under a min)."""
        h, w = self.cfg.height, self.cfg.width
        self.tile_shape = (tile_rows, tile_cols)
        u_range, v_range, origins = [], [], []
        for row in range(0, h, tile_rows):
            for col in range(0, w, tile_cols):
                origins.append((row, col))
                u_range.append((col + 0.5, min(col + tile_cols, w) - 0.5))
                v_range.append((row + 0.5, min(row + tile_rows, h) - 0.5))
        self.tile_origin = torch.tensor(origins, device=self.device)  # [tiles, 2] first (row, col)
        self.tile_u = torch.tensor(u_range, device=self.device).T  # [2, tiles] first and last pixel-centre u
        self.tile_v = torch.tensor(v_range, device=self.device).T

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
        origin = body_position + body_rotation @ self.mount_offset
        return origin, body_rotation @ mount_rotation

    @torch.no_grad()
    def render(self, scene: Scene, origin: Tensor, rotation: Tensor) -> Tensor:
        """Z-depth images [n, H, W] seen from camera poses (origin [n, 3], world_from_camera [n, 3, 3]).

        Every (env, obstacle) pair is culled by range and by the exact image rectangle of a bounding capsule; the
        surviving pairs are cast only over the image tiles that rectangle touches, and the hits are min-reduced
        into the image. The result equals casting every pixel against every obstacle, which is what the camera
        does when ``sync_free``.
        """
        n = origin.shape[0]
        directions = torch.einsum("ij,nkj->nik", self.pixel_directions, rotation)  # [n, R, 3] world frame
        t = ground_ray_hit(origin, directions, scene.ground_height).reshape(-1)  # [n * R]
        if self.sync_free:
            for family in scene.families:
                if family.count:
                    t = torch.minimum(t, family.ray_hit(origin, directions).amin(-1).reshape(-1))
        elif scene.obstacle_mask.shape[1]:
            overlap = self._tile_overlap(scene, origin, rotation)  # [K_total, n, tiles]
            per_family = overlap.flatten(1).sum(-1).split([family.count for family in scene.families])
            counts = torch.stack([c.sum() for c in per_family]).tolist()  # one sync for all families
            triples = overlap.nonzero().split(counts)  # grouped by entry, hence by family
            offset = 0
            for family, family_triples in zip(scene.families, triples, strict=True):
                if family_triples.shape[0]:
                    entry_ids, env_ids, tile_ids = family_triples.unbind(-1)
                    pixels, hits = self._cast_rays(family, env_ids, entry_ids - offset, tile_ids, origin, rotation)
                    t.scatter_reduce_(0, pixels.reshape(-1), hits.reshape(-1), "amin")
                offset += family.count
        depth = torch.where(t < self.cfg.max_range, t, self.cfg.max_range)
        return depth.reshape(n, self.cfg.height, self.cfg.width)

    def _cast_rays(self, family, env_ids, entry_ids, tile_ids, origin, rotation) -> tuple[Tensor, Tensor]:
        """Flat pixel ids and ray parameters [M, pixels per tile] of entry ``entry_ids`` of env ``env_ids`` over
        tile ``tile_ids``. Only per-row data is gathered; the rays themselves are computed from pixel indices."""
        rows = family.select(env_ids, entry_ids)
        return self._hit(
            rows,
            env_ids,
            origin.index_select(0, env_ids),
            rotation.index_select(0, env_ids),
            self.tile_origin.index_select(0, tile_ids),
        )

    def _tile_hits(self, rows, env_ids: Tensor, origin: Tensor, rotation: Tensor, tile_origin: Tensor):
        """(flat pixel ids, ray parameters) [M, P] for single-entry rows; pure arithmetic, fuses when compiled."""
        h, w = self.cfg.height, self.cfg.width
        tile_rows, tile_cols = self.tile_shape
        offset = torch.arange(tile_rows * tile_cols, device=env_ids.device)
        row = (tile_origin[:, :1] + offset // tile_cols).clamp(max=h - 1)  # [M, P] partial tiles repeat edges
        col = (tile_origin[:, 1:] + offset % tile_cols).clamp(max=w - 1)
        lateral = -(col + 0.5 - self.cx) / self.fx
        vertical = -(row + 0.5 - self.cy) / self.fy
        # world direction = R @ (1, lateral, vertical)
        directions = (
            rotation[:, None, :, 0]
            + lateral[..., None] * rotation[:, None, :, 1]
            + vertical[..., None] * rotation[:, None, :, 2]
        )
        hits = rows.ray_hit(origin, directions)[..., 0]
        return env_ids[:, None] * (h * w) + row * w + col, hits

    def _tile_overlap(self, scene: Scene, origin: Tensor, rotation: Tensor) -> Tensor:
        """Mask [K_total, n, tiles]: the entry is within reach and its image rectangle touches the tile."""
        u_low, u_high, v_low, v_high = self._bounds(scene, origin, rotation).transpose(0, 2)[..., None].unbind(0)
        return (
            (u_high >= self.tile_u[0])
            & (u_low <= self.tile_u[1])
            & (v_high >= self.tile_v[0])
            & (v_low <= self.tile_v[1])
        )

    def _image_bounds(self, scene: Scene, origin: Tensor, rotation: Tensor) -> Tensor:
        """Image rectangles [n, K_total, 4] = (u_low, u_high, v_low, v_high); empty for entries out of reach.

        Materialised on its own (and compiled on its own) so that the per-tile test does not recompute it.
        """
        reach = self.max_ray_length
        near = (scene.obstacle_sdf(origin[:, None])[:, 0] <= reach) & scene.obstacle_mask  # exact distance
        end_a, end_b, radius = scene.obstacle_capsules(origin, reach)
        radius = radius * (1 + 1e-4) + 1e-4  # numerical safety margin: the bound must stay conservative
        local_a = torch.einsum("nkc,ncj->nkj", end_a - origin[:, None], rotation)  # camera frame
        local_b = torch.einsum("nkc,ncj->nkj", end_b - origin[:, None], rotation)
        u_low, u_high, v_low, v_high = self._capsule_rectangle(local_a, local_b, radius)
        return torch.stack([torch.where(near, u_low, INF), u_high, v_low, v_high], -1)

    def _capsule_rectangle(self, a: Tensor, b: Tensor, radius: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Conservative image rectangle (u_low, u_high, v_low, v_high) of capsules given in the camera frame.

        The axis is split at the plane x = radius + margin. The far part lies wholly in front of the camera, where
        u = cx - fx y/x and v = cy - fy z/x are quasi-linear, so the union of its end spheres' exact rectangles
        bounds it. The near part (axis x in [-radius, radius + margin]) is bounded through its axis-aligned box:
        a box with y > 0 throughout can only appear at u < cx - fx y_min/x_max, and so on. Parts behind the camera
        (axis x < -radius) cannot be hit by any ray and contribute nothing.
        """
        split = radius + 0.05
        x_a, step = a[..., 0], b - a
        dx = step[..., 0]
        # A (near-)zero dx (a sphere, or an axis parallel to the image plane) becomes +1e-9: the clamped
        # parameters below then select the whole axis for the one part that contains it, nothing for the other.
        dx = torch.where(dx.abs() < 1e-9, torch.full_like(dx, 1e-9), dx)
        t_split, t_back = (split - x_a) / dx, (-radius - x_a) / dx
        forward = dx > 0
        zero, one = torch.zeros_like(dx), torch.ones_like(dx)
        far = (torch.where(forward, t_split.clamp(0, 1), zero), torch.where(forward, one, t_split.clamp(0, 1)))
        near_t = (torch.minimum(t_back, t_split).clamp(0, 1), torch.maximum(t_back, t_split).clamp(0, 1))
        far_empty = far[0] >= far[1]
        far_a, far_b = a + far[0][..., None] * step, a + far[1][..., None] * step
        ua, va = self._sphere_rectangle(far_a, radius)
        ub, vb = self._sphere_rectangle(far_b, radius)
        rect = [
            torch.minimum(ua[0], ub[0]),
            torch.maximum(ua[1], ub[1]),
            torch.minimum(va[0], vb[0]),
            torch.maximum(va[1], vb[1]),
        ]
        rect = [torch.where(far_empty, INF if i % 2 == 0 else -INF, value) for i, value in enumerate(rect)]
        near_a, near_b = a + near_t[0][..., None] * step, a + near_t[1][..., None] * step
        near_empty = near_t[0] >= near_t[1]
        low = torch.minimum(near_a, near_b) - radius[..., None]
        high = torch.maximum(near_a, near_b) + radius[..., None]
        x_max = high[..., 0].clamp_min(1e-9)
        near_u = self._box_range(low[..., 1], high[..., 1], x_max, self.fx, self.cx)
        near_v = self._box_range(low[..., 2], high[..., 2], x_max, self.fy, self.cy)
        near_rect = [near_u[0], near_u[1], near_v[0], near_v[1]]
        near_rect = [torch.where(near_empty, INF if i % 2 == 0 else -INF, v) for i, v in enumerate(near_rect)]
        return (
            torch.minimum(rect[0], near_rect[0]),
            torch.maximum(rect[1], near_rect[1]),
            torch.minimum(rect[2], near_rect[2]),
            torch.maximum(rect[3], near_rect[3]),
        )

    @staticmethod
    def _box_range(low: Tensor, high: Tensor, x_max: Tensor, focal: float, centre: float) -> tuple[Tensor, Tensor]:
        """Image range of points with lateral coordinate in [low, high] and depth in (0, x_max]."""
        positive, negative = low > 0, high < 0
        image_low = torch.where(negative, centre - focal * high / x_max, -INF)
        image_high = torch.where(positive, centre - focal * low / x_max, INF)
        return image_low, image_high

    def _sphere_rectangle(self, center: Tensor, radius: Tensor) -> tuple[tuple[Tensor, Tensor], tuple[Tensor, Tensor]]:
        """Image-coordinate ranges ((u_low, u_high), (v_low, v_high)) of spheres given in the camera frame.

        Pixel columns are half-planes through the camera's z axis, rows half-planes through its y axis, so the
        exact column range follows from the two tangents to the sphere's shadow on the x-y plane (rows: x-z).
        """
        x, y, z = center.unbind(-1)
        return self._tangent_range(x, y, radius, self.fx, self.cx), self._tangent_range(x, z, radius, self.fy, self.cy)

    @staticmethod
    def _tangent_range(x: Tensor, lateral: Tensor, radius: Tensor, focal: float, centre: float):
        """Image range ``centre - focal * slope`` over the slopes of rays that meet a circle (centre (x, lateral)).

        Tangent slopes solve (s x - l)^2 = r^2 (1 + s^2); this is exact for a circle wholly in front (x > r), the
        only case the caller passes (other entries are masked by it).
        """
        r2 = radius * radius
        denominator = (x * x - r2).clamp_min(1e-12)
        root = radius * torch.sqrt((x * x + lateral * lateral - r2).clamp_min(0.0))
        low = centre - focal * (x * lateral + root) / denominator
        high = centre - focal * (x * lateral - root) / denominator
        return low, high
