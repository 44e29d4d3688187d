"""Batched primitive obstacles: signed distance, nearest surface point, point-inside and exact ray intersection.

Each primitive family is a dataclass of tensors with a leading ``[n_envs, K]`` shape and a boolean ``mask`` that
marks the real entries (padding lets envs hold different obstacle counts). Queries broadcast over a point or ray
dimension: points ``[n_envs, P, 3]`` give ``[n_envs, P, K]`` distances; rays (origin ``[n_envs, 3]``, directions
``[n_envs, R, 3]``) give ray parameters ``[n_envs, R, K]`` with ``inf`` where a ray misses or an entry is padding.
A ray parameter ``t`` means the hit point is ``origin + t * direction`` (directions need not be unit length).

Points inside a primitive have a negative distance; every formula is the exact Euclidean distance, so the
distance is also a valid lower bound for culling.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor

from mad.sim import tensors

INF = float("inf")
_EPS = 1e-12


def safe_norm(x: Tensor, dim: int = -1, keepdim: bool = False) -> Tensor:
    """Euclidean norm with a finite gradient at zero."""
    return torch.sqrt((x * x).sum(dim=dim, keepdim=keepdim) + _EPS)


def _nonzero(x: Tensor) -> Tensor:
    """Replace exact zeros (and tiny values) by a signed tiny value so that divisions give +-huge, not NaN."""
    tiny = torch.full_like(x, 1e-20)
    return torch.where(x.abs() < 1e-20, torch.where(x < 0, -tiny, tiny), x)


class _Batched:
    """Shared batching helpers for the primitive dataclasses: env selection, scatter and candidate gather."""

    mask: Tensor

    def take(self, env_ids: Tensor):
        """The sub-batch of envs ``env_ids``."""
        return tensors.take(self, env_ids)

    def put(self, env_ids: Tensor, other) -> None:
        """Overwrite envs ``env_ids`` in place with ``other`` (same K)."""
        tensors.put(self, env_ids, other)

    def select(self, env_ids: Tensor, entry_ids: Tensor):
        """One entry per row: a batch of ``len(env_ids)`` rows with K = 1 holding entry ``entry_ids[i]`` of env
        ``env_ids[i]`` (the camera casts each candidate's rays as its own row)."""
        flat = env_ids * self.count + entry_ids
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            out[f.name] = value.flatten(0, 1).index_select(0, flat)[:, None]  # index_select: fast on CPU
        return dataclasses.replace(self, **out)

    @property
    def count(self) -> int:
        return self.mask.shape[1]


@dataclass
class Spheres(_Batched):
    center: Tensor  # [n, K, 3]
    radius: Tensor  # [n, K]
    mask: Tensor  # [n, K] bool

    def sdf(self, points: Tensor) -> Tensor:
        offset = points[:, :, None, :] - self.center[:, None]  # [n, P, K, 3]
        dist = safe_norm(offset) - self.radius[:, None]
        return torch.where(self.mask[:, None], dist, INF)

    def nearest(self, points: Tensor) -> Tensor:
        offset = points[:, :, None, :] - self.center[:, None]
        unit = offset / safe_norm(offset, keepdim=True)
        return self.center[:, None] + self.radius[:, None, :, None] * unit  # [n, P, K, 3]

    def culling_capsule(self, origin: Tensor, reach: float) -> tuple[Tensor, Tensor, Tensor]:
        """A capsule (ends [n, K, 3] and [n, K, 3], radius [n, K]) enclosing the part of each entry that lies
        within ``reach`` of ``origin`` [n, 3]; used by the camera to bound where an entry can appear."""
        return self.center, self.center, self.radius

    def ray_hit(self, origin: Tensor, directions: Tensor) -> Tensor:
        to_origin = origin[:, None, :] - self.center  # [n, K, 3]
        half_b = torch.einsum("nrc,nkc->nrk", directions, to_origin)  # [n, R, K]
        a = (directions * directions).sum(-1)[:, :, None]  # [n, R, 1]
        c = ((to_origin * to_origin).sum(-1) - self.radius**2)[:, None, :]  # [n, 1, K]
        disc = half_b * half_b - a * c
        root = torch.sqrt(disc.clamp_min(0.0))
        t_exit = (-half_b + root) / a
        t_entry = (-half_b - root) / a
        hit = (disc >= 0) & (t_exit >= 0) & self.mask[:, None]
        return torch.where(hit, t_entry.clamp_min(0.0), INF)


@dataclass
class Boxes(_Batched):
    center: Tensor  # [n, K, 3]
    half_extent: Tensor  # [n, K, 3]
    rotation: Tensor  # [n, K, 3, 3], columns are the box axes in the world (world_from_box)
    mask: Tensor  # [n, K] bool

    def _local(self, points: Tensor) -> Tensor:
        offset = points[:, :, None, :] - self.center[:, None]  # [n, P, K, 3]
        return torch.einsum("npkc,nkcj->npkj", offset, self.rotation)  # R^T (p - c)

    def sdf(self, points: Tensor) -> Tensor:
        excess = self._local(points).abs() - self.half_extent[:, None]  # [n, P, K, 3]
        largest = excess.amax(-1)
        dist = torch.where(largest > 0, safe_norm(excess.clamp_min(0.0)), largest)
        return torch.where(self.mask[:, None], dist, INF)

    def nearest(self, points: Tensor) -> Tensor:
        local = self._local(points)
        half = self.half_extent[:, None].expand_as(local)
        clamped = torch.maximum(torch.minimum(local, half), -half)
        excess = local.abs() - half
        inside = excess.amax(-1, keepdim=True) <= 0
        face = excess.argmax(-1, keepdim=True) == torch.arange(3, device=excess.device)  # nearest face axis when inside
        snapped = torch.where(face, torch.where(local >= 0, half, -half), local)
        surface = torch.where(inside, snapped, clamped)
        return self.center[:, None] + torch.einsum("nkij,npkj->npki", self.rotation, surface)

    def culling_capsule(self, origin: Tensor, reach: float) -> tuple[Tensor, Tensor, Tensor]:
        # Axis along the longest half extent; the radius covers the other two (tight for tall, thin boxes).
        longest = self.half_extent.argmax(-1, keepdim=True)  # [n, K, 1]
        half_length = self.half_extent.gather(-1, longest)
        radius = torch.sqrt((self.half_extent**2).sum(-1) - half_length[..., 0] ** 2)
        axis = torch.gather(self.rotation, -1, longest[..., None].expand(*longest.shape[:-1], 3, 1))[..., 0]
        return self.center - half_length * axis, self.center + half_length * axis, radius

    def ray_hit(self, origin: Tensor, directions: Tensor) -> Tensor:
        local_origin = torch.einsum("nkc,nkcj->nkj", origin[:, None, :] - self.center, self.rotation)  # [n, K, 3]
        # R^T d as broadcast multiply-adds (fuses under torch.compile; a batched 3x3 matmul does not)
        rot = self.rotation[:, None]  # [n, 1, K, 3, 3]
        d = directions[:, :, None, :]  # [n, R, 1, 3]
        local_dir = d[..., 0:1] * rot[..., 0, :] + d[..., 1:2] * rot[..., 1, :] + d[..., 2:3] * rot[..., 2, :]
        local_dir = _nonzero(local_dir)  # [n, R, K, 3]
        inv = 1.0 / local_dir
        t_low = (-self.half_extent - local_origin)[:, None] * inv
        t_high = (self.half_extent - local_origin)[:, None] * inv
        t_entry = torch.minimum(t_low, t_high).amax(-1)
        t_exit = torch.maximum(t_low, t_high).amin(-1)
        hit = (t_entry <= t_exit) & (t_exit >= 0) & self.mask[:, None]
        return torch.where(hit, t_entry.clamp_min(0.0), INF)


@dataclass
class Cylinders(_Batched):
    """Vertical capped cylinders: axis along world z from ``z_range[..., 0]`` to ``z_range[..., 1]``."""

    center: Tensor  # [n, K, 2] axis position (x, y)
    radius: Tensor  # [n, K]
    z_range: Tensor  # [n, K, 2] (z_min, z_max)
    mask: Tensor  # [n, K] bool

    def _radial_and_height(self, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        offset_xy = points[:, :, None, :2] - self.center[:, None]  # [n, P, K, 2]
        radial = safe_norm(offset_xy) - self.radius[:, None]
        z = points[:, :, None, 2]
        height = torch.maximum(self.z_range[:, None, :, 0] - z, z - self.z_range[:, None, :, 1])
        return offset_xy, radial, height

    def sdf(self, points: Tensor) -> Tensor:
        _, radial, height = self._radial_and_height(points)
        excess = torch.stack([radial, height], -1)
        outside = safe_norm(excess.clamp_min(0.0))
        inside = excess.amax(-1)
        dist = torch.where(inside > 0, outside, inside)
        return torch.where(self.mask[:, None], dist, INF)

    def nearest(self, points: Tensor) -> Tensor:
        offset_xy, radial, height = self._radial_and_height(points)
        z = points[:, :, None, 2]
        z_min, z_max = self.z_range[:, None, :, 0], self.z_range[:, None, :, 1]
        distance_xy = safe_norm(offset_xy, keepdim=True)
        unit_xy = offset_xy / distance_xy
        radius = self.radius[:, None, :, None]
        # Outside: clamp to the solid. Inside: push to the closer of the side wall and the nearer cap.
        outside_xy = self.center[:, None] + unit_xy * torch.minimum(distance_xy, radius)
        outside_z = torch.minimum(torch.maximum(z, z_min), z_max)
        inside = (radial <= 0) & (height <= 0)
        side_closer = radial >= height
        wall_xy = self.center[:, None] + unit_xy * radius
        cap_z = torch.where(z - z_min < z_max - z, z_min, z_max)
        xy = torch.where((inside & side_closer)[..., None], wall_xy, outside_xy)
        xy = torch.where((inside & ~side_closer)[..., None], points[:, :, None, :2].expand_as(xy), xy)
        zz = torch.where(inside & ~side_closer, cap_z, torch.where(inside, z.expand_as(cap_z), outside_z))
        return torch.cat([xy, zz[..., None]], -1)

    def culling_capsule(self, origin: Tensor, reach: float) -> tuple[Tensor, Tensor, Tensor]:
        # The axis segment, clipped to the z window within reach (a tall column is only seen in part).
        z = origin[:, None, 2]
        low = torch.maximum(self.z_range[..., 0], z - reach)
        high = torch.maximum(torch.minimum(self.z_range[..., 1], z + reach), low)
        return torch.cat([self.center, low[..., None]], -1), torch.cat([self.center, high[..., None]], -1), self.radius

    def ray_hit(self, origin: Tensor, directions: Tensor) -> Tensor:
        to_origin = origin[:, None, :2] - self.center  # [n, K, 2]
        d_xy = directions[..., :2]  # [n, R, 2]
        a = (d_xy * d_xy).sum(-1)[:, :, None].clamp_min(1e-20)  # [n, R, 1]
        half_b = torch.einsum("nrc,nkc->nrk", d_xy, to_origin)
        c = ((to_origin * to_origin).sum(-1) - self.radius**2)[:, None, :]
        disc = half_b * half_b - a * c
        root = torch.sqrt(disc.clamp_min(0.0))
        t_side_in = (-half_b - root) / a
        t_side_out = (-half_b + root) / a
        inv_z = 1.0 / _nonzero(directions[..., 2])[:, :, None]  # [n, R, 1]
        t_z0 = (self.z_range[:, None, :, 0] - origin[:, None, None, 2]) * inv_z
        t_z1 = (self.z_range[:, None, :, 1] - origin[:, None, None, 2]) * inv_z
        t_entry = torch.maximum(t_side_in, torch.minimum(t_z0, t_z1))
        t_exit = torch.minimum(t_side_out, torch.maximum(t_z0, t_z1))
        hit = (disc >= 0) & (t_entry <= t_exit) & (t_exit >= 0) & self.mask[:, None]
        return torch.where(hit, t_entry.clamp_min(0.0), INF)


def ground_sdf(points: Tensor, ground_height: Tensor) -> Tensor:
    """Signed height above the ground plane z = ground_height: [n, P]."""
    return points[..., 2] - ground_height[:, None]


def ground_ray_hit(origin: Tensor, directions: Tensor, ground_height: Tensor) -> Tensor:
    """Ray parameter of the ground plane hit ([n, R]); 0 for an origin below the ground, inf for no hit."""
    height = origin[:, 2] - ground_height  # [n]
    dz = directions[..., 2]
    t = -height[:, None] / _nonzero(dz)
    t = torch.where((dz < 0) & (t >= 0), t, INF)
    return torch.where(height[:, None] <= 0, torch.zeros_like(t), t)
