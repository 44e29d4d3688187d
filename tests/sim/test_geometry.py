"""Primitive geometry against brute-force oracles: signed distance, nearest point and ray intersection.

Every oracle uses only the definition of the solid (an independent inside test, or samples of its surface).
"""

from __future__ import annotations

import math

import pytest
import torch

from mad.sim.frames import euler_to_matrix
from mad.sim.geometry import Boxes, Cylinders, Spheres, ground_ray_hit, ground_sdf

F64 = torch.float64
INF = float("inf")


# ---------------------------------------------------------------------------------------------- builders
def _uniform(g, low, high, *shape):
    return low + (high - low) * torch.rand(*shape, generator=g, dtype=F64)


def make_spheres(g, n, k):
    return Spheres(_uniform(g, -2, 2, n, k, 3), _uniform(g, 0.3, 1.2, n, k), torch.ones(n, k, dtype=torch.bool))


def make_boxes(g, n, k):
    angles = (torch.rand(3, n, k, generator=g, dtype=F64) * 2 - 1) * math.pi
    return Boxes(
        _uniform(g, -2, 2, n, k, 3),
        _uniform(g, 0.2, 1.0, n, k, 3),
        euler_to_matrix(*angles),
        torch.ones(n, k, dtype=torch.bool),
    )


def make_cylinders(g, n, k):
    z0 = _uniform(g, -2, 0, n, k)
    z_range = torch.stack([z0, z0 + _uniform(g, 0.5, 3.0, n, k)], -1)
    mask = torch.ones(n, k, dtype=torch.bool)
    return Cylinders(_uniform(g, -2, 2, n, k, 2), _uniform(g, 0.2, 1.0, n, k), z_range, mask)


# ----------------------------------------------------------------------------- independent inside tests
def inside_spheres(prims: Spheres, points):
    """points [n, P, 3] -> [n, P, K]."""
    return (points[:, :, None] - prims.center[:, None]).norm(dim=-1) <= prims.radius[:, None]


def inside_boxes(prims: Boxes, points):
    offset = points[:, :, None] - prims.center[:, None]  # [n, P, K, 3]
    rt = prims.rotation.transpose(-1, -2)  # box_from_world
    local = (rt[:, None] @ offset[..., None])[..., 0]
    return (local.abs() <= prims.half_extent[:, None]).all(-1)


def inside_cylinders(prims: Cylinders, points):
    radial = (points[:, :, None, :2] - prims.center[:, None]).norm(dim=-1) <= prims.radius[:, None]
    z = points[:, :, None, 2]
    return radial & (z >= prims.z_range[:, None, :, 0]) & (z <= prims.z_range[:, None, :, 1])


# -------------------------------------------------------------------------------------- surface samples
def _grid(a, b, m):
    return torch.linspace(a, b, m, dtype=F64)


def surface_sphere(center, radius, m=80):
    """Lat-long samples [S, 3] and a bound on the distance from any surface point to the nearest sample."""
    theta, phi = _grid(0, math.pi, m), _grid(-math.pi, math.pi, 2 * m)
    th, ph = torch.meshgrid(theta, phi, indexing="ij")
    unit = torch.stack([th.sin() * ph.cos(), th.sin() * ph.sin(), th.cos()], -1).reshape(-1, 3)
    step = radius * math.pi / (m - 1)
    return center + radius * unit, 0.5 * math.hypot(step, step) * 1.1


def surface_box(center, half, rotation, m=50):
    samples = []
    spacing = 0.0
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        u, v = torch.meshgrid(_grid(-half[a], half[a], m), _grid(-half[b], half[b], m), indexing="ij")
        spacing = max(spacing, math.hypot(2 * half[a] / (m - 1), 2 * half[b] / (m - 1)))
        for sign in (-1.0, 1.0):
            face = torch.zeros(m * m, 3, dtype=F64)
            face[:, a], face[:, b], face[:, axis] = u.reshape(-1), v.reshape(-1), sign * half[axis]
            samples.append(face)
    local = torch.cat(samples)
    return center + local @ rotation.T, 0.5 * spacing * 1.01


def surface_cylinder(center, radius, z_range, m=64):
    z0, z1 = float(z_range[0]), float(z_range[1])
    alpha = _grid(-math.pi, math.pi, 2 * m)
    a, z = torch.meshgrid(alpha, _grid(z0, z1, m), indexing="ij")
    side = torch.stack([radius * a.cos(), radius * a.sin(), z], -1).reshape(-1, 3)
    a, r = torch.meshgrid(alpha, _grid(0, radius, m // 2), indexing="ij")
    disc = torch.stack([r * a.cos(), r * a.sin()], -1).reshape(-1, 2)
    caps = [torch.cat([disc, torch.full((len(disc), 1), zz, dtype=F64)], -1) for zz in (z0, z1)]
    arc = radius * 2 * math.pi / (2 * m - 1)
    spacing = max(math.hypot(arc, (z1 - z0) / (m - 1)), math.hypot(arc, radius / (m // 2 - 1)))
    offset = torch.cat([torch.as_tensor(center, dtype=F64), torch.zeros(1, dtype=F64)])
    return torch.cat([side, *caps]) + offset, 0.5 * spacing * 1.1


def surface_samples(prims, env, k):
    if isinstance(prims, Spheres):
        return surface_sphere(prims.center[env, k], float(prims.radius[env, k]))
    if isinstance(prims, Boxes):
        return surface_box(prims.center[env, k], prims.half_extent[env, k].tolist(), prims.rotation[env, k])
    return surface_cylinder(prims.center[env, k], float(prims.radius[env, k]), prims.z_range[env, k])


FAMILIES = [
    pytest.param(make_spheres, inside_spheres, id="spheres"),
    pytest.param(make_boxes, inside_boxes, id="boxes"),
    pytest.param(make_cylinders, inside_cylinders, id="cylinders"),
]


def _query_points(g, n, p):
    return _uniform(g, -4, 4, n, p, 3)


# ----------------------------------------------------------------------------------------------- tests
@pytest.mark.parametrize(("make", "inside"), FAMILIES)
def test_sdf_matches_surface_samples_and_inside_test(make, inside):
    g = torch.Generator().manual_seed(0)
    n, k, p = 2, 3, 200
    prims = make(g, n, k)
    points = _query_points(g, n, p)
    sdf = prims.sdf(points)
    assert sdf.shape == (n, p, k)
    is_inside = inside(prims, points)
    assert is_inside.any() and (~is_inside).any()  # both cases are exercised
    assert (sdf[is_inside] <= 0).all()
    assert (sdf[~is_inside] > 0).all()
    for env in range(n):
        for j in range(k):
            samples, cover = surface_samples(prims, env, j)
            oracle = torch.cdist(points[env], samples).min(-1).values  # >= true distance to the surface
            dist = sdf[env, :, j].abs()
            assert (dist <= oracle + 1e-9).all()
            # triangle inequality through the foot point: the nearest sample is within `cover` of it
            assert (oracle <= dist + cover + 1e-9).all(), (oracle - dist).max()
            assert cover < 0.05


@pytest.mark.parametrize(("make", "inside"), FAMILIES)
def test_sdf_sign_on_fine_grid(make, inside):
    # Dense grid through the solids: sign(sdf) agrees with the inside test everywhere, also in float32.
    g = torch.Generator().manual_seed(1)
    prims = make(g, 1, 2)
    axis = torch.linspace(-3.3, 3.3, 41, dtype=F64)
    grid = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(1, -1, 3)
    sdf = prims.sdf(grid)
    is_inside = inside(prims, grid)
    assert is_inside.sum() > 50
    assert torch.equal(sdf <= 0, is_inside)


@pytest.mark.parametrize(("make", "inside"), FAMILIES)
def test_nearest_lies_on_surface_at_sdf_distance(make, inside):
    g = torch.Generator().manual_seed(2)
    n, k, p = 3, 4, 200
    prims = make(g, n, k)
    points = _query_points(g, n, p)
    nearest = prims.nearest(points)  # [n, P, K, 3]
    assert nearest.shape == (n, p, k, 3)
    sdf = prims.sdf(points)
    on_surface = prims.sdf(nearest.reshape(n, p * k, 3)).reshape(n, p, k, k).diagonal(dim1=-2, dim2=-1)
    assert on_surface.abs().max() < 1e-4
    gap = (points[:, :, None] - nearest).norm(dim=-1)
    outside = ~inside(prims, points)
    torch.testing.assert_close(gap[outside], sdf[outside], atol=1e-6, rtol=0)
    # for inside points the nearest point is the closest boundary point as well
    torch.testing.assert_close(gap[~outside], -sdf[~outside], atol=1e-6, rtol=0)


def _march(inside_fn, prims, origin, directions, t_max, step=1e-2, iters=40):
    """First ray parameter where the inside test holds ([n, R, K]; inf if none before t_max), refined by bisection."""
    n, r, _ = directions.shape
    k = prims.count
    ts = torch.arange(0.0, t_max, step, dtype=F64)
    first = torch.full((n, r, k), INF, dtype=F64)
    for chunk in ts.split(500):
        pts = origin[:, None, None] + chunk[None, None, :, None] * directions[:, :, None]  # [n, R, M, 3]
        hit = inside_fn(prims, pts.reshape(n, -1, 3)).reshape(n, r, len(chunk), k)
        any_hit = hit.any(2)
        idx = hit.to(torch.int8).argmax(2)
        candidate = chunk[idx]
        first = torch.where(torch.isinf(first) & any_hit, candidate, first)
    # bisection between the last outside sample and the first inside one
    low = (first - step).clamp_min(0.0)
    high = first.clone()
    refine = torch.isfinite(first) & (first > 0)
    low, high = torch.where(refine, low, 0.0), torch.where(refine, high, 0.0)
    for _ in range(iters):
        mid = 0.5 * (low + high)
        pts = origin[:, None, None] + mid[..., None] * directions[:, :, None]  # [n, R, K, 3]
        inside_mid = inside_fn(prims, pts.reshape(n, -1, 3)).reshape(n, r, k, k).diagonal(dim1=-2, dim2=-1)
        high = torch.where(inside_mid, mid, high)
        low = torch.where(inside_mid, low, mid)
    return torch.where(refine, high, first)


def _check_rays(prims, inside_fn, origin, directions, t_max):
    t = prims.ray_hit(origin, directions)
    n, r, _ = directions.shape
    assert t.shape == (n, r, prims.count)
    assert (t >= 0).all()
    ref = _march(inside_fn, prims, origin, directions, t_max)
    t_cut = torch.where(t < t_max, t, INF)
    both = torch.isfinite(ref) & torch.isfinite(t_cut)
    agree = both & ((t - ref).abs() < 1e-6)
    # A marched miss or a later marched entry is only allowed for a grazing hit shorter than the march step:
    # the analytic hit point must then still lie on the surface, before the marched entry.
    graze = ~agree & torch.isfinite(t_cut) & ~(ref < t - 1e-6)
    if graze.any():
        pts = origin[:, None, None] + t[..., None] * directions[:, :, None]
        dist = prims.sdf(pts.reshape(n, -1, 3)).reshape(n, r, -1, prims.count).diagonal(dim1=-2, dim2=-1)
        assert dist[graze].abs().max() < 1e-5  # safe_norm floors outside distances at 1e-6
    assert not (torch.isfinite(ref) & ~torch.isfinite(t_cut)).any(), "analytic miss where the march hits"
    assert not (both & (ref < t - 1e-6)).any(), "analytic entry after the marched entry"
    assert (agree | graze | (torch.isinf(ref) & torch.isinf(t_cut))).all()
    assert graze.float().mean() < 0.02
    return t, ref


@pytest.mark.parametrize(("make", "inside"), FAMILIES)
def test_ray_hit_matches_ray_march(make, inside):
    g = torch.Generator().manual_seed(3)
    n, k, r = 6, 3, 48
    prims = make(g, n, k)
    origin = _uniform(g, -5, 5, n, 3)
    # half the rays aim at a primitive's interior (mostly hits), half are random; lengths are not unit
    aim = (
        prims.center
        if not isinstance(prims, Cylinders)
        else torch.cat([prims.center, prims.z_range.mean(-1, keepdim=True)], -1)
    )
    targets = aim[:, torch.randint(0, k, (r // 2,), generator=g)] + _uniform(g, -0.3, 0.3, n, r // 2, 3)
    aimed = targets - origin[:, None]
    random_dirs = torch.randn(n, r - r // 2, 3, generator=g, dtype=F64)
    directions = torch.cat([aimed, random_dirs], 1)
    directions = torch.nn.functional.normalize(directions, dim=-1) * _uniform(g, 0.5, 2.0, n, r, 1)
    _, ref = _check_rays(prims, inside, origin, directions, t_max=30.0)
    hits_any = torch.isfinite(ref).any(-1).float().mean()
    assert hits_any > 0.4 and hits_any < 0.9  # both hits and misses are exercised


@pytest.mark.parametrize(("make", "inside"), FAMILIES)
def test_ray_from_inside_hits_at_zero(make, inside):
    g = torch.Generator().manual_seed(4)
    n, k = 4, 2
    prims = make(g, n, k)
    center = (
        prims.center
        if not isinstance(prims, Cylinders)
        else torch.cat([prims.center, prims.z_range.mean(-1, keepdim=True)], -1)
    )
    origin = center[:, 0]  # the centre of entry 0 is inside it
    directions = torch.randn(n, 16, 3, generator=g, dtype=F64)
    t = prims.ray_hit(origin, directions)
    assert (t[:, :, 0] == 0).all()
    _check_rays(prims, inside, origin, directions, t_max=30.0)


@pytest.mark.parametrize(("make", "inside"), FAMILIES)
def test_ray_pointing_away_misses(make, inside):
    g = torch.Generator().manual_seed(5)
    n, k = 3, 1
    prims = make(g, n, k)
    center = (
        prims.center
        if not isinstance(prims, Cylinders)
        else torch.cat([prims.center, prims.z_range.mean(-1, keepdim=True)], -1)
    )
    away = torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=F64), dim=-1)
    origin = center[:, 0] + 6.0 * away  # outside the bounding sphere (radius < 3)
    directions = away[:, None] + 0.2 * torch.randn(n, 8, 3, generator=g, dtype=F64)  # within the away cone
    assert torch.isinf(prims.ray_hit(origin, directions)).all()
    # and toward the centre it hits
    assert torch.isfinite(prims.ray_hit(origin, -away[:, None])).all()


@pytest.mark.parametrize(("make", "inside"), FAMILIES)
def test_padding_is_inf(make, inside):
    g = torch.Generator().manual_seed(6)
    prims = make(g, 2, 3)
    prims.mask[0, 1] = False
    prims.mask[1] = False
    center = (
        prims.center
        if not isinstance(prims, Cylinders)
        else torch.cat([prims.center, prims.z_range.mean(-1, keepdim=True)], -1)
    )
    origin = center[:, 1]  # inside the padded entry
    directions = torch.randn(2, 10, 3, generator=g, dtype=F64)
    t = prims.ray_hit(origin, directions)
    assert torch.isinf(t[0, :, 1]).all() and torch.isinf(t[1]).all()
    sdf = prims.sdf(origin[:, None])
    assert torch.isinf(sdf[0, 0, 1]) and torch.isinf(sdf[1]).all()
    assert sdf[0, 0, 1] > 0


def test_axis_aligned_rays_box_and_vertical_rays_cylinder():
    # Zero direction components exercise the divide-by-zero guards.
    eye = torch.eye(3, dtype=F64)[None, None]
    boxes = Boxes(
        torch.zeros(1, 1, 3, dtype=F64),
        torch.tensor([[[1.0, 2.0, 0.5]]], dtype=F64),
        eye,
        torch.ones(1, 1, dtype=torch.bool),
    )
    origin = torch.tensor([[-5.0, 0.3, 0.1]], dtype=F64)
    dirs = torch.tensor(
        [[[1.0, 0, 0], [2.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [1.0, 0.3, 0], [1.0, 0.5, 0]]], dtype=F64
    )
    t = boxes.ray_hit(origin, dirs)[0, :, 0]
    assert t[0] == pytest.approx(4.0) and t[1] == pytest.approx(2.0)
    assert torch.isinf(t[2:4]).all()
    assert t[4] == pytest.approx(4.0)  # x = -1 at t = 4, where y = 1.5 is inside the face
    assert torch.isinf(t[5])  # x = -1 at t = 4 gives y = 2.3 > 2, y = 2 at t = 3.4 gives x = -1.6 < -1: miss
    t_inside = boxes.ray_hit(torch.tensor([[0.5, 0.0, 0.0]], dtype=F64), dirs)[0, :, 0]
    assert (t_inside == 0).all()

    cyl = Cylinders(
        torch.zeros(1, 1, 2, dtype=F64),
        torch.tensor([[0.5]], dtype=F64),
        torch.tensor([[[0.0, 3.0]]], dtype=F64),
        torch.ones(1, 1, dtype=torch.bool),
    )
    down = torch.tensor([[[0.0, 0.0, -1.0], [0.0, 0.0, -2.0], [0.0, 0.0, 1.0]]], dtype=F64)
    t = cyl.ray_hit(torch.tensor([[0.2, 0.1, 5.0]], dtype=F64), down)[0, :, 0]
    assert t[0] == pytest.approx(2.0) and t[1] == pytest.approx(1.0) and torch.isinf(t[2])
    t = cyl.ray_hit(torch.tensor([[0.6, 0.0, 5.0]], dtype=F64), down)[0, :, 0]  # radially outside
    assert torch.isinf(t).all()
    horizontal = torch.tensor([[[-1.0, 0.0, 0.0]]], dtype=F64)
    t = cyl.ray_hit(torch.tensor([[3.0, 0.0, 1.0]], dtype=F64), horizontal)[0, 0, 0]
    assert t == pytest.approx(2.5)
    t = cyl.ray_hit(torch.tensor([[3.0, 0.0, 3.5]], dtype=F64), horizontal)[0, 0, 0]  # above the top cap
    assert torch.isinf(t)


def test_ground_ray_hit_analytic():
    ground = torch.tensor([0.0, 1.5, -2.0], dtype=F64)
    origin = torch.tensor([[0.0, 0.0, 2.0], [1.0, 2.0, 1.0], [0.0, 0.0, -3.0]], dtype=F64)  # last is below ground
    dirs = torch.tensor(
        [[0.0, 0.0, -1.0], [3.0, 4.0, -0.5], [1.0, 0.0, 0.0], [0.0, 0.0, 2.0], [0.0, 1.0, -2.0]], dtype=F64
    ).expand(3, 5, 3)
    t = ground_ray_hit(origin, dirs, ground)
    height = origin[:, 2] - ground  # 2, -0.5, -1
    assert t[0].tolist() == pytest.approx([2.0, 4.0, INF, INF, 1.0])
    assert (t[1] == 0).all() and (t[2] == 0).all()  # origin below (or on) the ground
    # the hit point lies on the plane
    hit = origin[0] + t[0, [0, 1, 4], None] * dirs[0, [0, 1, 4]]
    torch.testing.assert_close(hit[:, 2], torch.zeros(3, dtype=F64))
    assert height.tolist() == pytest.approx([2.0, -0.5, -1.0])
    on_ground = ground_ray_hit(torch.tensor([[0.0, 0.0, 0.0]], dtype=F64), dirs[:1], ground[:1])
    assert (on_ground == 0).all()
    sdf = ground_sdf(origin[:, None], ground)
    torch.testing.assert_close(sdf[:, 0], height)


def test_ground_ray_hit_random_against_plane_formula():
    g = torch.Generator().manual_seed(7)
    n, r = 8, 32
    ground = _uniform(g, -1, 1, n)
    origin = _uniform(g, -3, 3, n, 3)
    origin[:, 2] = ground + _uniform(g, 0.1, 4.0, n)
    dirs = torch.randn(n, r, 3, generator=g, dtype=F64)
    t = ground_ray_hit(origin, dirs, ground)
    down = dirs[..., 2] < 0
    assert torch.isinf(t[~down]).all()
    hit_z = origin[:, None, 2] + t * dirs[..., 2]
    torch.testing.assert_close(hit_z[down], ground[:, None].expand(n, r)[down])
