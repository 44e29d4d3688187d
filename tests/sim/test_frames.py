"""Frames: yaw rotation, body attitude from thrust, quaternion conversions."""

from __future__ import annotations

import math

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mad.sim.frames import (
    body_rotation,
    euler_to_matrix,
    heading_yaw,
    local_to_world,
    matrix_to_quaternion,
    quaternion_to_matrix,
    world_to_local,
    yaw_rotation,
)

F64 = torch.float64
seeds = st.integers(min_value=0, max_value=2**31 - 1)


def _assert_rotation(r: torch.Tensor, atol: float = 1e-10) -> None:
    eye = torch.eye(3, dtype=r.dtype).expand_as(r)
    torch.testing.assert_close(r.transpose(-1, -2) @ r, eye, atol=atol, rtol=0)
    torch.testing.assert_close(torch.linalg.det(r), torch.ones(r.shape[:-2], dtype=r.dtype), atol=atol, rtol=0)


def _unit_headings(n: int, g: torch.Generator) -> torch.Tensor:
    return torch.nn.functional.normalize(torch.randn(n, 2, generator=g, dtype=F64), dim=-1)


@settings(max_examples=25, deadline=None)
@given(seeds)
def test_yaw_rotation_orthonormal_and_inverse_maps(seed):
    g = torch.Generator().manual_seed(seed)
    n = 16
    heading = _unit_headings(n, g)
    r = yaw_rotation(heading)
    _assert_rotation(r)
    # x axis is the heading, z axis is world z
    torch.testing.assert_close(r[:, :2, 0], heading)
    torch.testing.assert_close(r[:, 2], torch.tensor([0.0, 0.0, 1.0], dtype=F64).expand(n, 3))
    torch.testing.assert_close(heading_yaw(heading), torch.atan2(heading[:, 1], heading[:, 0]))
    for shape in ((n, 3), (n, 5, 3), (n, 2, 4, 3)):
        v = torch.randn(shape, generator=g, dtype=F64)
        torch.testing.assert_close(local_to_world(world_to_local(v, r), r), v)
        torch.testing.assert_close(world_to_local(local_to_world(v, r), r), v)
        # world_to_local is R^T v, norms are preserved
        flat = v.reshape(n, -1, 3)
        expected = torch.einsum("nji,npj->npi", r, flat).reshape(shape)
        torch.testing.assert_close(world_to_local(v, r), expected)
        torch.testing.assert_close(world_to_local(v, r).norm(dim=-1), v.norm(dim=-1))


def test_world_to_local_of_heading_is_forward():
    heading = torch.tensor([[0.0, 1.0], [-1.0, 0.0], [math.sqrt(0.5), -math.sqrt(0.5)]], dtype=F64)
    r = yaw_rotation(heading)
    world = torch.cat([heading, torch.zeros(3, 1, dtype=F64)], -1)
    torch.testing.assert_close(world_to_local(world, r), torch.tensor([[1.0, 0, 0]] * 3, dtype=F64))


@settings(max_examples=25, deadline=None)
@given(seeds, st.booleans())
def test_body_rotation_properties(seed, upright):
    g = torch.Generator().manual_seed(seed)
    n = 32
    heading = _unit_headings(n, g)
    thrust = torch.randn(n, 3, generator=g, dtype=F64) * 10
    if upright:
        thrust[:, 2] = thrust[:, 2].abs() + 1e-3
    h3 = torch.cat([heading, torch.zeros(n, 1, dtype=F64)], -1)
    z_dir = thrust / thrust.norm(dim=-1, keepdim=True)
    # keep away from the documented degenerate case (thrust horizontal and along the heading)
    raw_x = z_dir[:, 2:3] * h3 - (h3 * z_dir).sum(-1, keepdim=True) * torch.tensor([0, 0, 1.0], dtype=F64)
    keep = raw_x.norm(dim=-1) > 1e-3
    r = body_rotation(thrust, heading)[keep]
    heading, thrust, z_dir = heading[keep], thrust[keep], z_dir[keep]
    _assert_rotation(r, atol=1e-7)  # safe_norm's 1e-12 floor costs ~1e-9 near degenerate thrust
    torch.testing.assert_close(r[:, :, 2], z_dir)
    x = r[:, :, 0]
    lateral = torch.stack([-heading[:, 1], heading[:, 0], torch.zeros_like(heading[:, 0])], -1)
    torch.testing.assert_close((x * lateral).sum(-1), torch.zeros(len(x), dtype=F64), atol=1e-9, rtol=0)
    if upright:
        assert ((x[:, :2] * heading).sum(-1) >= 0).all()


def test_body_rotation_hover_equals_yaw_rotation():
    g = torch.Generator().manual_seed(0)
    heading = _unit_headings(8, g)
    thrust = torch.tensor([[0.0, 0.0, 9.81]], dtype=F64).expand(8, 3)
    torch.testing.assert_close(body_rotation(thrust, heading), yaw_rotation(heading))


def test_euler_to_matrix_is_rotation_and_composition():
    g = torch.Generator().manual_seed(1)
    angles = (torch.rand(3, 64, generator=g, dtype=F64) * 2 - 1) * math.pi
    r = euler_to_matrix(*angles)
    _assert_rotation(r)
    zero = torch.zeros(64, dtype=F64)
    rz = euler_to_matrix(zero, zero, angles[2])
    ry = euler_to_matrix(zero, angles[1], zero)
    rx = euler_to_matrix(angles[0], zero, zero)
    torch.testing.assert_close(r, rz @ ry @ rx)
    # positive pitch is nose down: body x rotates toward -z
    pitched = euler_to_matrix(torch.tensor(0.0), torch.tensor(0.3), torch.tensor(0.0))
    assert pitched[2, 0] < 0


def _axis_angle(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Quaternion (w, x, y, z) of a rotation by ``angle`` about unit ``axis``."""
    return torch.cat([torch.cos(angle / 2)[..., None], torch.sin(angle / 2)[..., None] * axis], -1)


def _assert_quaternion_round_trip(q: torch.Tensor, atol: float) -> None:
    m = quaternion_to_matrix(q)
    _assert_rotation(m, atol=atol)
    q2 = matrix_to_quaternion(m)
    torch.testing.assert_close(q2.norm(dim=-1), torch.ones(len(q), dtype=q.dtype), atol=atol, rtol=0)
    assert (q2[:, 0] >= 0).all()
    torch.testing.assert_close(quaternion_to_matrix(q2), m, atol=atol, rtol=0)
    # same rotation: q2 = +-q
    torch.testing.assert_close((q2 * q).sum(-1).abs(), torch.ones(len(q), dtype=q.dtype), atol=atol, rtol=0)


@settings(max_examples=25, deadline=None)
@given(seeds)
def test_quaternion_round_trip_random(seed):
    g = torch.Generator().manual_seed(seed)
    q = torch.nn.functional.normalize(torch.randn(64, 4, generator=g, dtype=F64), dim=-1)
    _assert_quaternion_round_trip(q, atol=1e-10)
    q = torch.where(q[:, :1] < 0, -q, q)
    torch.testing.assert_close(matrix_to_quaternion(quaternion_to_matrix(q)), q)


def test_quaternion_round_trip_near_half_turn():
    g = torch.Generator().manual_seed(2)
    axis = torch.nn.functional.normalize(torch.randn(40, 3, generator=g, dtype=F64), dim=-1)
    axis[:3] = torch.eye(3, dtype=F64)  # principal axes, where the trace branch is worst
    delta = torch.tensor([0.0, 1e-9, 1e-6, 1e-3, -1e-6], dtype=F64).repeat(8)
    q = _axis_angle(axis, math.pi - delta)
    _assert_quaternion_round_trip(q, atol=1e-9)
    # identity and tiny rotations
    q_small = _axis_angle(axis, delta.abs())
    _assert_quaternion_round_trip(q_small, atol=1e-9)


def test_quaternion_from_euler_matrices_float32():
    g = torch.Generator().manual_seed(3)
    angles = (torch.rand(3, 128, generator=g) * 2 - 1) * math.pi
    r = euler_to_matrix(*angles)
    q = matrix_to_quaternion(r)
    torch.testing.assert_close(quaternion_to_matrix(q), r, atol=1e-5, rtol=0)
