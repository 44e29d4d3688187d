"""Frames: the gravity-aligned local (yaw-only) frame, body attitude from thrust, quaternions.

Conventions (used everywhere in the project):
- World frame: z up, gravity ``(0, 0, -g)``.
- Local frame: the world rotated about z by the heading yaw; its x axis lies in the vertical plane of body x.
  ``R_local`` is ``world_from_local``: ``v_world = R_local @ v_local``.
- Body frame: z along the thrust acceleration, x in the vertical plane of the heading, y = z x x.
  ``R_body`` is ``world_from_body``.
- Quaternions are ``(w, x, y, z)`` with ``w >= 0``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from mad.sim.geometry import safe_norm


def yaw_rotation(heading: Tensor) -> Tensor:
    """``world_from_local`` rotation [n, 3, 3] from a unit horizontal heading [n, 2]."""
    cos, sin = heading[..., 0], heading[..., 1]
    zero, one = torch.zeros_like(cos), torch.ones_like(cos)
    rows = [
        torch.stack([cos, -sin, zero], -1),
        torch.stack([sin, cos, zero], -1),
        torch.stack([zero, zero, one], -1),
    ]
    return torch.stack(rows, -2)


def world_to_local(vectors: Tensor, rotation: Tensor) -> Tensor:
    """Rotate world vectors [n, ..., 3] into the frame whose ``world_from_frame`` rotation is [n, 3, 3]."""
    shape = vectors.shape
    flat = vectors.reshape(shape[0], -1, 3)
    return torch.einsum("npi,nij->npj", flat, rotation).reshape(shape)


def local_to_world(vectors: Tensor, rotation: Tensor) -> Tensor:
    shape = vectors.shape
    flat = vectors.reshape(shape[0], -1, 3)
    return torch.einsum("nij,npj->npi", rotation, flat).reshape(shape)


def body_rotation(thrust: Tensor, heading: Tensor) -> Tensor:
    """``world_from_body`` [n, 3, 3]: body z along ``thrust`` [n, 3], body x in the vertical plane of ``heading``.

    x_b is the unit vector of span(heading, e_z) orthogonal to z_b: ``z_bz * h - (h . z_b) * e_z``. It degenerates
    only for a horizontal thrust along the heading (a 90 deg pitch), where it falls back to the world z axis.
    """
    z_body = thrust / safe_norm(thrust, keepdim=True)
    along = (heading * z_body[..., :2]).sum(-1, keepdim=True)  # h . z_b, with h horizontal
    x_body = torch.cat([z_body[..., 2:3] * heading, -along], -1)
    x_body = x_body / safe_norm(x_body, keepdim=True)
    y_body = torch.linalg.cross(z_body, x_body)
    return torch.stack([x_body, y_body, z_body], -1)


def euler_to_matrix(roll: Tensor, pitch: Tensor, yaw: Tensor) -> Tensor:
    """Rotation ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` [..., 3, 3] (angles in radians, positive pitch = nose down)."""
    cr, sr = torch.cos(roll), torch.sin(roll)
    cp, sp = torch.cos(pitch), torch.sin(pitch)
    cy, sy = torch.cos(yaw), torch.sin(yaw)
    rows = [
        torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
        torch.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
        torch.stack([-sp, cp * sr, cp * cr], -1),
    ]
    return torch.stack(rows, -2)


def matrix_to_quaternion(rotation: Tensor) -> Tensor:
    """Unit quaternion ``(w, x, y, z)``, ``w >= 0``, of rotation matrices [..., 3, 3] (Shepperd's method)."""
    m = rotation
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    candidates = torch.stack(
        [
            torch.stack(
                [1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1
            ),
            torch.stack(
                [
                    m[..., 2, 1] - m[..., 1, 2],
                    1 + 2 * m[..., 0, 0] - trace,
                    m[..., 0, 1] + m[..., 1, 0],
                    m[..., 0, 2] + m[..., 2, 0],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 0, 1] + m[..., 1, 0],
                    1 + 2 * m[..., 1, 1] - trace,
                    m[..., 1, 2] + m[..., 2, 1],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 1, 0] - m[..., 0, 1],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 1, 2] + m[..., 2, 1],
                    1 + 2 * m[..., 2, 2] - trace,
                ],
                -1,
            ),
        ],
        -2,
    )  # [..., 4, 4]; row i is 2 * q_i * q, numerically best where |q_i| is largest
    diag = torch.stack([trace, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    best = diag.argmax(-1)
    q = torch.gather(candidates, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: Tensor) -> Tensor:
    w, x, y, z = q.unbind(-1)
    rows = [
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ]
    return torch.stack(rows, -2)


def heading_yaw(heading: Tensor) -> Tensor:
    """Yaw angle (rad) of a horizontal heading vector [n, 2]."""
    return torch.atan2(heading[..., 1], heading[..., 0])


DEG = math.pi / 180.0
