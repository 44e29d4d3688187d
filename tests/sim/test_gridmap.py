"""Robocentric grid maps: geometry, OGM, current VGM, carry-over and packing, each against an independent oracle.

Oracles run in float64 and share no code with :mod:`mad.sim.gridmap`: per-primitive inside tests for the OGM, an
exact segment / box test (and dense sampling) per voxel for the VGM, a per-voxel loop over the 8 anchors for the
carry-over. Measure-zero ties (a point within 1e-5 of a voxel face, a segment through a voxel edge or corner) are
excluded explicitly and counted.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from grid_oracles import segment_box, voxel_centres  # tests/sim is on sys.path

from mad.config import ConfigError
from mad.sim import tensors
from mad.sim.camera import Camera, CameraConfig
from mad.sim.frames import DEG, body_rotation, euler_to_matrix, yaw_rotation
from mad.sim.geometry import Boxes, Cylinders, Spheres
from mad.sim.gridmap import (
    Grid,
    GridConfig,
    _ray_setup,
    _ray_voxels,
    _slot_layout,
    _walk_chunk,
    carry_visibility,
    current_visibility,
    occupancy,
    pack,
    unpack,
    update_visibility,
)
from mad.sim.scene import Scene, SceneConfig, generate_scene

F64 = torch.float64
CPU = torch.device("cpu")
TIE = 1e-5  # metres: voxels whose boundary lies this close to a segment are ties
BACKENDS = pytest.mark.parametrize("backend", ["torch", "numba"])  # the visibility kernels


def _heading(yaw: torch.Tensor) -> torch.Tensor:
    return torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)


def _free_positions(scene: Scene, g: torch.Generator, clearance: float = 0.3) -> torch.Tensor:
    """Random positions in free space inside the arena (below 6 m)."""
    n = scene.n_envs
    low, high = scene.arena_low.clone(), scene.arena_high.clone()
    low[:, 2], high[:, 2] = 0.5, 6.0
    out = scene.start.clone()
    found = torch.zeros(n, dtype=torch.bool)
    for _ in range(200):
        candidate = low + (high - low) * torch.rand(n, 3, generator=g)
        ok = (scene.sdf(candidate[:, None])[:, 0] > clearance) & ~found
        out[ok] = candidate[ok]
        found |= ok
        if found.all():
            break
    assert found.all()
    return out


# ------------------------------------------------------------------------------------------------ geometry
def test_grid_geometry_and_index_order():
    grid = Grid(GridConfig())
    assert grid.shape == (20, 20, 10) and grid.n_voxels == 4000
    assert grid.centers.shape == (4000, 3)
    torch.testing.assert_close(grid.centers.double(), voxel_centres(grid.cfg), rtol=0, atol=1e-6)
    # (0.1, -0.1, 0.3) lies in ix = floor(3.1 / 0.4) = 7, iy = floor(3.9 / 0.4) = 9, iz = floor(2.3 / 0.4) = 5
    index, inside = grid.voxel_of(torch.tensor([[0.1, -0.1, 0.3], [5.01, 0.0, 0.0], [-3.0, -4.0, -2.0]]))
    assert index.tolist() == [(7 * 20 + 9) * 10 + 5, -1, 0] and inside.tolist() == [True, False, True]
    torch.testing.assert_close(grid.centers[1495], torch.tensor([0.0, -0.2, 0.2]), rtol=0, atol=1e-6)
    assert grid.flat_index(torch.tensor(19), torch.tensor(19), torch.tensor(9)).item() == 3999


def test_config_validation():
    assert GridConfig(x_range=(-1.05, 1.05), y_range=(0.0, 0.6), z_range=(-0.3, 0.3), voxel_size=0.3).shape == (7, 2, 2)
    with pytest.raises(ConfigError, match=r"grid\.x_range"):
        GridConfig(x_range=(-3.0, 5.1))
    with pytest.raises(ConfigError, match=r"grid\.voxel_size"):
        GridConfig(voxel_size=0.0)
    with pytest.raises(ConfigError, match=r"grid\.z_range"):
        GridConfig(z_range=(1.0, -1.0))
    with pytest.raises(ConfigError, match="free_on_no_return"):
        GridConfig(free_on_no_return=1)  # type: ignore[arg-type]


def test_occupancy_marks_the_documented_index():
    """A small sphere around the world image of local point (0.1, -0.1, 0.3) occupies exactly voxel 1495."""
    grid = Grid(GridConfig())
    position = torch.tensor([[2.0, 1.0, 3.13]])
    rotation = yaw_rotation(_heading(torch.tensor([0.7])))
    centre = position + torch.einsum("nij,j->ni", rotation, torch.tensor([0.0, -0.2, 0.2]))  # voxel 1495 centre
    spheres = Spheres(centre[:, None], torch.tensor([[0.05]]), torch.ones(1, 1, dtype=torch.bool))
    empty_boxes = Boxes(torch.zeros(1, 0, 3), torch.zeros(1, 0, 3), torch.zeros(1, 0, 3, 3), torch.zeros(1, 0).bool())
    empty_cylinders = Cylinders(torch.zeros(1, 0, 2), torch.zeros(1, 0), torch.zeros(1, 0, 2), torch.zeros(1, 0).bool())
    zeros = torch.zeros(1, 3)
    scene = Scene(spheres, empty_boxes, empty_cylinders, torch.tensor([-10.0]), zeros, zeros, zeros, zeros)
    assert occupancy(grid, scene, position, rotation)[0].nonzero()[:, 0].tolist() == [1495]


# ----------------------------------------------------------------------------------------------- occupancy
def _inside_margin(scene: Scene, points: torch.Tensor) -> torch.Tensor:
    """min over solids of a signed inside measure [n, P] (float64): <= 0 inside; |value| bounds the distance to
    the boundary from above inside and from below outside, so |value| > TIE means no tie."""
    scene = tensors.cast(scene, F64)
    p = points[:, :, None, :]  # [n, P, 1, 3]
    margins = [p[..., 0, 2] - scene.ground_height[:, None]]
    s = scene.spheres
    if s.count:
        m = (p - s.center[:, None]).norm(dim=-1) - s.radius[:, None]
        margins.append(torch.where(s.mask[:, None], m, math.inf).amin(-1))
    b = scene.boxes
    if b.count:
        q = torch.einsum("npkw,nkwa->npka", p - b.center[:, None], b.rotation)  # box frame
        m = (q.abs() - b.half_extent[:, None]).amax(-1)
        margins.append(torch.where(b.mask[:, None], m, math.inf).amin(-1))
    c = scene.cylinders
    if c.count:
        radial = (p[..., :2] - c.center[:, None]).norm(dim=-1) - c.radius[:, None]
        z = p[..., 2]
        height = torch.maximum(c.z_range[:, None, :, 0] - z, z - c.z_range[:, None, :, 1])
        m = torch.maximum(radial, height)
        margins.append(torch.where(c.mask[:, None], m, math.inf).amin(-1))
    return torch.stack(margins, -1).amin(-1)


@pytest.mark.parametrize("kind", ["cluttered", "forest", "corridor"])
def test_occupancy_matches_brute_force(kind, device):
    g = torch.Generator().manual_seed({"cluttered": 1, "forest": 2, "corridor": 3}[kind])
    n = 4
    scene = generate_scene(SceneConfig(kind=kind), n, g, CPU)
    grid = Grid(GridConfig())
    # positions anywhere in the arena (inside obstacles too) and near the obstacles; random yaw
    position = scene.arena_low + (scene.arena_high - scene.arena_low) * torch.rand(n, 3, generator=g)
    position[:2, 2] = 1.0 + 2.0 * torch.rand(2, generator=g)
    yaw = (2 * torch.rand(n, generator=g) - 1) * math.pi
    rotation = yaw_rotation(_heading(yaw))
    on_device = Grid(GridConfig(), device)
    got = occupancy(on_device, tensors.to(scene, device), position.to(device), rotation.to(device)).cpu()
    centres = voxel_centres(grid.cfg)
    world = position.double()[:, None] + torch.einsum("nij,vj->nvi", rotation.double(), centres)
    margin = _inside_margin(scene, world)
    expected = margin <= 0
    tie = margin.abs() < TIE
    assert tie.sum() <= 4
    assert expected.sum() > 0.05 * expected.numel() and (~expected).sum() > 0.3 * expected.numel()
    assert torch.equal(got & ~tie, expected & ~tie)
    # the same as Scene.contains on the voxel centres (the definition), away from ties
    contains = scene.contains(world.float())
    assert torch.equal(got & ~tie, contains & ~tie)


def test_occupancy_tilted_boxes_and_padding():
    """Strongly tilted boxes and padded (masked) entries: entries with mask False never occupy anything."""
    g = torch.Generator().manual_seed(4)
    n, k = 3, 6
    centre = torch.rand(n, k, 3, generator=g) * torch.tensor([6.0, 6.0, 3.0]) - torch.tensor([2.0, 3.0, 1.5])
    half = 0.2 + torch.rand(n, k, 3, generator=g)
    angles = (2 * torch.rand(3, n, k, generator=g) - 1) * math.pi
    boxes = Boxes(centre, half, euler_to_matrix(*angles), torch.rand(n, k, generator=g) < 0.7)
    spheres = Spheres(centre + 0.5, 0.3 + torch.rand(n, k, generator=g), torch.rand(n, k, generator=g) < 0.5)
    z = torch.stack([torch.rand(n, k, generator=g) - 2, torch.rand(n, k, generator=g) + 0.5], -1)
    cylinders = Cylinders(centre[..., :2] - 0.7, 0.1 + torch.rand(n, k, generator=g), z, torch.rand(n, k) < 0.6)
    zeros = torch.zeros(n, 3)
    scene = Scene(spheres, boxes, cylinders, torch.full((n,), -1.7), zeros, zeros, zeros, zeros)
    grid = Grid(GridConfig())
    position = torch.zeros(n, 3)
    rotation = yaw_rotation(_heading(torch.tensor([0.0, 1.0, -2.5])))
    got = occupancy(grid, scene, position, rotation)
    world = torch.einsum("nij,vj->nvi", rotation.double(), voxel_centres(grid.cfg))
    margin = _inside_margin(scene, world)
    tie = margin.abs() < TIE
    assert tie.sum() <= 2
    assert torch.equal(got & ~tie, (margin <= 0) & ~tie)


# ---------------------------------------------------------------------------------------- current visibility
def _segments(camera: Camera, depth, origin, rotation, position, local_rotation, free_on_no_return=True):
    """Pixel segments in the local frame, float64: (start [n, 3], end [n, P, 3], used [n, P])."""
    max_range = camera.cfg.max_range
    d = depth.reshape(depth.shape[0], -1).double()
    used = torch.ones_like(d, dtype=torch.bool) if free_on_no_return else d < max_range
    d = d.clamp(max=max_range)
    directions = torch.einsum("nij,pj->npi", rotation.double(), camera.pixel_directions.double())
    end_world = origin.double()[:, None] + d[..., None] * directions
    r = local_rotation.double()
    start = torch.einsum("nji,nj->ni", r, origin.double() - position.double())
    end = torch.einsum("nji,npj->npi", r, end_world - position.double()[:, None])
    return start, end, used


def _exact_voxels(grid: Grid, start, end, chunk: int = 96):
    """(must [R, V], may [R, V]): the segment meets the voxel shrunk / grown by TIE."""
    centres = voxel_centres(grid.cfg)
    half = grid.voxel_size / 2
    must, may = [], []
    for i in range(0, end.shape[0], chunk):
        e = end[i : i + chunk]
        must.append(segment_box(start, e, centres - half + TIE, centres + half - TIE))
        may.append(segment_box(start, e, centres - half - TIE, centres + half + TIE))
    return torch.cat(must), torch.cat(may)


def _sampled_voxels(grid: Grid, start, end, samples: int = 2048):
    """Voxels [R, V] that hold one of ``samples + 1`` evenly spaced points of each segment (end point included)."""
    t = torch.linspace(0.0, 1.0, samples + 1, dtype=F64)
    points = start + t[None, :, None] * (end - start)[:, None, :]  # [R, S, 3]
    low = torch.tensor(grid.low, dtype=F64)
    cell = torch.floor((points - low) / grid.voxel_size).long()
    size = torch.tensor(grid.shape)
    inside = ((cell >= 0) & (cell < size)).all(-1)
    x, y, z = grid.shape
    flat = torch.where(inside, (cell[..., 0] * y + cell[..., 1]) * z + cell[..., 2], x * y * z)
    out = torch.zeros(end.shape[0], x * y * z + 1, dtype=torch.bool)
    out.scatter_(1, flat, True)
    return out[:, :-1]


def _random_views(kind: str, n: int, seed: int, camera: Camera):
    """Scene, drone poses (random position, yaw, tilt, mount jitter), camera poses and rendered depth."""
    g = torch.Generator().manual_seed(seed)
    scene = generate_scene(SceneConfig(kind=kind), n, g, CPU)
    position = _free_positions(scene, g)
    heading = _heading((2 * torch.rand(n, generator=g) - 1) * math.pi)
    thrust = torch.tensor([0.0, 0.0, 9.81]) + 4 * (2 * torch.rand(n, 3, generator=g) - 1)
    mount = camera.sample_mount(n, g)
    origin, camera_rotation = camera.pose(position, body_rotation(thrust, heading), mount)
    depth = camera.render(scene, origin, camera_rotation)
    return scene, position, yaw_rotation(heading), origin, camera_rotation, depth


OFFSET_GRID = GridConfig(x_range=(0.8, 4.8), y_range=(-2.0, 2.4), z_range=(-1.2, 0.8), voxel_size=0.4)


@pytest.mark.parametrize(
    ("kind", "seed", "cfg"),
    [
        ("cluttered", 11, GridConfig()),
        ("forest", 12, GridConfig()),
        ("corridor", 13, GridConfig()),
        ("cluttered", 14, OFFSET_GRID),  # the camera lies outside this grid: segments enter through its faces
    ],
    ids=["cluttered", "forest", "corridor", "camera-outside"],
)
@BACKENDS
def test_current_visibility_is_exact_per_segment(kind, seed, cfg, backend, device):
    if backend == "numba" and device.type != "cpu":
        pytest.skip("the numba kernels run on the CPU")
    camera = Camera(CameraConfig(height=9, width=16))
    grid = Grid(dataclasses.replace(cfg, backend=backend))
    n = 2
    _, position, local_rotation, origin, camera_rotation, depth = _random_views(kind, n, seed, camera)
    assert (depth < camera.cfg.max_range).any() and (depth >= camera.cfg.max_range).any()
    steps = grid.ray_steps(camera)
    voxels = _ray_voxels(
        depth.reshape(n, -1),
        camera.pixel_directions,
        origin,
        camera_rotation,
        position,
        local_rotation,
        grid.low,
        grid.voxel_size,
        grid.shape,
        camera.cfg.max_range,
        True,
        steps,
    )
    assert voxels.shape == (steps + 1, n, 9 * 16)  # [step, env, pixel]
    voxels = voxels.permute(1, 2, 0)
    on_device = Grid(dataclasses.replace(cfg, backend=backend), device)
    poses = [t.to(device) for t in (origin, camera_rotation, position, local_rotation)]
    visible = current_visibility(on_device, depth.to(device), Camera(camera.cfg, device), *poses).cpu()
    start, end, _ = _segments(camera, depth, origin, camera_rotation, position, local_rotation)
    v = grid.n_voxels
    ties = 0
    for e in range(n):
        own = voxels[e] - e * v  # global index -> this env's voxel; unused slots (>= n * V) -> beyond V
        assert (
            ((own >= 0) & (own < v)) | ((voxels[e] >= n * v) & (voxels[e] < _slot_layout(n, grid.shape, steps)[1]))
        ).all()
        per_ray = torch.zeros(end.shape[1], v + 1, dtype=torch.bool)
        per_ray.scatter_(1, own.clamp(0, v), True)
        per_ray = per_ray[:, :v]
        must, may = _exact_voxels(grid, start[e], end[e])
        sampled = _sampled_voxels(grid, start[e], end[e])
        assert (sampled <= may).all()  # the two oracles agree
        tie = may & ~must
        ties += int(tie.sum())
        assert (must <= per_ray).all(), "missed voxels"
        assert (per_ray <= may).all(), "extra voxels"
        assert (sampled & ~tie <= per_ray).all()
        assert (must.any(0) <= visible[e]).all() and (visible[e] <= may.any(0)).all()
        assert torch.equal(visible[e], per_ray.any(0))
        assert visible[e].sum() > 30
    assert ties <= 4


def test_compiled_walk_matches_eager_walk():
    """The functional, chunked walk of the compiled path (run eagerly here) equals the in-place eager walk."""
    camera = Camera(CameraConfig(height=6, width=8))
    grid = Grid(GridConfig())
    n = 3
    _, position, local_rotation, origin, camera_rotation, depth = _random_views("cluttered", n, 15, camera)
    args = [depth.reshape(n, -1), camera.pixel_directions, origin, camera_rotation, position, local_rotation]
    args += [grid.low, grid.voxel_size, grid.shape, camera.cfg.max_range, True]
    chunk, chunks = 5, -(-grid.ray_steps(camera) // 5)
    steps = chunk * chunks
    state, total, constants, first_slots = _ray_setup(*args, steps)
    beyond = float(_slot_layout(n, grid.shape, steps)[0])
    slots = [first_slots]
    for i in range(chunks):
        state, more = _walk_chunk(state, total, constants, torch.tensor(float(i * chunk)), chunk, beyond)
        slots.append(more)
    assert torch.equal(torch.cat(slots), _ray_voxels(*args, steps))


@BACKENDS
def test_visibility_marks_corner_cuts(backend):
    """Segments that clip voxel corners by a few millimetres: dense sampling misses them, the traversal does not."""
    grid = Grid(GridConfig(backend=backend))
    camera = Camera(CameraConfig(height=1, width=1, hfov_deg=10, vfov_deg=10))  # one pixel along the optical axis
    g = torch.Generator().manual_seed(5)
    n = 64
    # camera frames rotated so that the optical axis crosses the lattice at generic, shallow angles
    roll, pitch, yaw = torch.rand(n, generator=g), 0.6 * torch.rand(n, generator=g) - 0.3, torch.rand(n, generator=g)
    camera_rotation = euler_to_matrix(roll, pitch, yaw)
    origin = 0.8 * (torch.rand(n, 3, generator=g) - 0.5)
    depth = 1.0 + 3.0 * torch.rand(n, 1, 1, generator=g)
    position, local_rotation = torch.zeros(n, 3), torch.eye(3).expand(n, 3, 3)
    visible = current_visibility(grid, depth, camera, origin, camera_rotation, position, local_rotation)
    start, end, _ = _segments(camera, depth, origin, camera_rotation, position, local_rotation)
    missed_by_sampling = 0
    for e in range(n):
        must, may = _exact_voxels(grid, start[e], end[e])
        sampled = _sampled_voxels(grid, start[e], end[e], samples=256)
        assert (must[0] <= visible[e]).all() and (visible[e] <= may[0]).all()
        missed_by_sampling += int((must[0] & ~sampled[0]).sum())
    assert missed_by_sampling > 0  # the case is exercised


@BACKENDS
def test_degenerate_segments(backend):
    """Axis-aligned segments (two direction components exactly zero) and zero-length segments (depth 0)."""
    grid = Grid(GridConfig(backend=backend))
    camera = Camera(CameraConfig(height=1, width=1, hfov_deg=10, vfov_deg=10))  # direction (1, 0, 0)
    n = 5
    origin = torch.tensor([[0.13, 0.07, 0.21], [0.13, 0.07, 0.21], [4.9, 3.9, 1.9], [0.1, 0.1, 2.5], [0.1] * 3])
    rotation = torch.eye(3).expand(n, 3, 3)
    # the third runs out of the grid at once; the fourth runs above it (parallel to its top face); the fifth is
    # an invalid (NaN) pixel
    depth = torch.tensor([2.0, 0.0, 3.0, 3.0, math.nan]).view(n, 1, 1)
    position = torch.zeros(n, 3)
    visible = current_visibility(grid, depth, camera, origin, rotation, position, rotation)
    # ix of x = 0.13 .. 2.13 is floor((x + 3) / 0.4) = 7 .. 12; iy = floor(4.07 / 0.4) = 10, iz = floor(2.21 / 0.4) = 5
    expected = [(ix * 20 + 10) * 10 + 5 for ix in range(7, 13)]
    assert visible[0].nonzero()[:, 0].tolist() == expected
    assert visible[1].nonzero()[:, 0].tolist() == [expected[0]]
    assert visible[2].nonzero()[:, 0].tolist() == [3999]
    assert not visible[3:].any()


def test_occupancy_many_overlapping_solids():
    """More than 255 solids: 16-bit level counters; 300 concentric spheres all contain the centre voxels."""
    k = 300
    grid = Grid(GridConfig())
    radius = torch.linspace(0.5, 1.5, k)[None]
    spheres = Spheres(torch.tensor([[[1.0, 0.5, 0.2]]]).expand(1, k, 3), radius, torch.ones(1, k, dtype=torch.bool))
    empty_boxes = Boxes(torch.zeros(1, 0, 3), torch.zeros(1, 0, 3), torch.zeros(1, 0, 3, 3), torch.zeros(1, 0).bool())
    empty_cylinders = Cylinders(torch.zeros(1, 0, 2), torch.zeros(1, 0), torch.zeros(1, 0, 2), torch.zeros(1, 0).bool())
    zeros = torch.zeros(1, 3)
    scene = Scene(spheres, empty_boxes, empty_cylinders, torch.tensor([-10.0]), zeros, zeros, zeros, zeros)
    rotation = torch.eye(3)[None]
    got = occupancy(grid, scene, zeros, rotation)
    margin = _inside_margin(scene, voxel_centres(grid.cfg)[None])
    tie = margin.abs() < TIE
    assert tie.sum() <= 2 and got.sum() > 100
    assert torch.equal(got & ~tie, (margin <= 0) & ~tie)


@BACKENDS
def test_no_return_pixels(backend):
    """Looking up into an empty sky: every pixel has no return. Mixed scenes: off marks only the hit pixels."""
    camera = Camera(CameraConfig(height=6, width=8))
    n = 2
    empty = generate_scene(SceneConfig(n_obstacles=0), n, torch.Generator().manual_seed(0), CPU)
    position = torch.tensor([[0.0, 0.0, 2.0], [1.0, -1.0, 3.0]])
    heading = _heading(torch.tensor([0.3, -2.0]))
    up = euler_to_matrix(torch.zeros(n), torch.full((n,), -80 * DEG), torch.zeros(n))  # camera pitched up
    origin, camera_rotation = camera.pose(position, body_rotation(torch.tensor([[0.0, 0.0, 9.81]] * n), heading), up)
    depth = camera.render(empty, origin, camera_rotation)
    assert (depth == camera.cfg.max_range).all()
    local_rotation = yaw_rotation(heading)
    on, off = Grid(GridConfig(backend=backend)), Grid(GridConfig(free_on_no_return=False, backend=backend))
    assert not current_visibility(off, depth, camera, origin, camera_rotation, position, local_rotation).any()
    visible = current_visibility(on, depth, camera, origin, camera_rotation, position, local_rotation)
    start, end, _ = _segments(camera, depth, origin, camera_rotation, position, local_rotation)
    for e in range(n):
        must, may = _exact_voxels(on, start[e], end[e])
        assert visible[e].sum() > 20
        assert (must.any(0) <= visible[e]).all() and (visible[e] <= may.any(0)).all()

    _, position, local_rotation, origin, camera_rotation, depth = _random_views("cluttered", n, 21, camera)
    hit = depth < camera.cfg.max_range
    assert hit.any() and (~hit).any()
    visible_on = current_visibility(on, depth, camera, origin, camera_rotation, position, local_rotation)
    visible_off = current_visibility(off, depth, camera, origin, camera_rotation, position, local_rotation)
    assert (visible_off <= visible_on).all() and (visible_off != visible_on).any()
    start, end, used = _segments(camera, depth, origin, camera_rotation, position, local_rotation, False)
    for e in range(n):
        if not used[e].any():
            assert not visible_off[e].any()
            continue
        must, may = _exact_voxels(off, start[e], end[e][used[e]])
        assert (must.any(0) <= visible_off[e]).all() and (visible_off[e] <= may.any(0)).all()


# ------------------------------------------------------------------------------------------------ carry-over
def _carry_oracle(grid: Grid, previous, previous_position, previous_rotation, position, rotation):
    """Direct per-voxel loop over the 8-anchor rule (float64 numpy); returns (carried [n, V], closest anchor-to-face
    distance in metres)."""
    x, y, z = grid.shape
    vs = grid.voxel_size
    low = np.array(grid.low)
    offsets = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * vs / 4
    out = np.zeros(previous.shape, dtype=bool)
    closest = math.inf
    for e in range(previous.shape[0]):
        pr, pp = previous_rotation[e].double().numpy(), previous_position[e].double().numpy()
        r, p = rotation[e].double().numpy(), position[e].double().numpy()
        for v in previous[e].nonzero()[:, 0].tolist():
            ix, rest = divmod(v, y * z)
            iy, iz = divmod(rest, z)
            centre = low + (np.array([ix, iy, iz]) + 0.5) * vs
            for anchor in centre + offsets:
                local = r.T @ (pr @ anchor + pp - p)
                u = (local - low) / vs
                closest = min(closest, float(np.abs(u - np.round(u)).min()) * vs)
                cell = np.floor(u).astype(int)
                if (cell >= 0).all() and (cell < np.array([x, y, z])).all():
                    out[e, (cell[0] * y + cell[1]) * z + cell[2]] = True
    return torch.from_numpy(out), closest


def _random_mask(n, v, g, p=0.3):
    return torch.rand(n, v, generator=g) < p


@pytest.mark.parametrize(
    "cfg",
    [
        GridConfig(),
        GridConfig(x_range=(-1.2, 1.2), y_range=(-0.8, 1.2), z_range=(-2.2, 2.6), voxel_size=0.2, history="anchors"),
    ],
    ids=["default", "tall"],
)
@BACKENDS
def test_carry_matches_anchor_loop(cfg, backend):
    grid = Grid(dataclasses.replace(cfg, backend=backend))
    g = torch.Generator().manual_seed(6)
    n = 4
    previous = _random_mask(n, grid.n_voxels, g, 0.05)
    previous_position = torch.randn(n, 3, generator=g)
    yaw0 = (2 * torch.rand(n, generator=g) - 1) * math.pi
    # pure yaw of 37 deg; yaw + translation (z up and down); a large forward jump (most voxels leave the grid)
    turn = torch.tensor([37.0, -37.0, 120.0, 5.0]) * DEG
    move = torch.tensor([[0.0, 0.0, 0.0], [0.31, -0.52, 0.23], [-0.7, 0.4, -0.61], [3.3, 0.2, -1.07]])
    previous_rotation = yaw_rotation(_heading(yaw0))
    rotation = yaw_rotation(_heading(yaw0 + turn))
    position = previous_position + torch.einsum("nij,nj->ni", previous_rotation, move)
    got = carry_visibility(grid, previous, previous_position, previous_rotation, position, rotation)
    expected, closest = _carry_oracle(grid, previous, previous_position, previous_rotation, position, rotation)
    assert closest > TIE
    assert torch.equal(got, expected)
    assert got[0].sum() > 0.5 * previous[0].sum()  # a pure turn keeps most of the map


@BACKENDS
def test_carry_identity_and_grid_exit(backend):
    grid = Grid(GridConfig(backend=backend))
    g = torch.Generator().manual_seed(7)
    n = 3
    previous = _random_mask(n, grid.n_voxels, g)
    position = 10 * torch.randn(n, 3, generator=g)
    rotation = yaw_rotation(_heading((2 * torch.rand(n, generator=g) - 1) * math.pi))
    assert torch.equal(carry_visibility(grid, previous, position, rotation, position, rotation), previous)
    # moving 8 m forward: the whole grid is left behind
    ahead = position + 8.0 * rotation[:, :, 0]
    assert not carry_visibility(grid, previous, position, rotation, ahead, rotation).any()
    # moving exactly one voxel forward: the map shifts by one ix, the last row (ix = 0) is forgotten
    step = position + grid.voxel_size * rotation[:, :, 0]
    shifted = carry_visibility(grid, previous, position, rotation, step, rotation).view(n, 20, 20, 10)
    expected = torch.zeros(n, 20, 20, 10, dtype=torch.bool)
    expected[:, :-1] = previous.view(n, 20, 20, 10)[:, 1:]
    assert torch.equal(shifted, expected)


# ----------------------------------------------------------------------------------------------- behaviour
def _hover_setup(seed: int):
    camera = Camera(CameraConfig())
    g = torch.Generator().manual_seed(seed)
    scene = generate_scene(SceneConfig(), 1, g, CPU)
    position = scene.start + torch.tensor([[0.0, 0.0, 0.11]])
    mount = camera.sample_mount(1, g)
    thrust = torch.tensor([[0.0, 0.0, 9.81]])
    return camera, scene, position, mount, thrust


@BACKENDS
def test_hover_keeps_the_map_stable(backend):
    camera, scene, position, mount, thrust = _hover_setup(8)
    grid = Grid(GridConfig(backend=backend))
    heading = _heading(torch.tensor([0.2]))
    rotation = yaw_rotation(heading)
    vgm = torch.zeros(1, grid.n_voxels, dtype=torch.bool)
    history = []
    for _ in range(30):
        origin, camera_rotation = camera.pose(position, body_rotation(thrust, heading), mount)
        depth = camera.render(scene, origin, camera_rotation)
        vgm = update_visibility(
            grid, vgm, position, rotation, depth, camera, origin, camera_rotation, position, rotation
        )
        history.append(vgm)
    assert history[0].sum() > 100
    assert all(torch.equal(h, history[0]) for h in history)


@BACKENDS
def test_turning_in_place_accumulates_visibility_all_around(backend):
    camera, scene, position, mount, thrust = _hover_setup(9)
    grid = Grid(GridConfig(backend=backend))
    vgm = torch.zeros(1, grid.n_voxels, dtype=torch.bool)
    yaw0 = 0.3
    previous_rotation = yaw_rotation(_heading(torch.tensor([yaw0])))
    counts = []
    for step in range(25):  # 0 .. 360 deg in steps of 15 deg
        heading = _heading(torch.tensor([yaw0 + step * 15 * DEG]))
        rotation = yaw_rotation(heading)
        origin, camera_rotation = camera.pose(position, body_rotation(thrust, heading), mount)
        depth = camera.render(scene, origin, camera_rotation)
        vgm = update_visibility(
            grid, vgm, position, previous_rotation, depth, camera, origin, camera_rotation, position, rotation
        )
        previous_rotation = rotation
        counts.append(int(vgm.sum()))
    assert counts[-1] > 2.5 * counts[0]
    centres = grid.centers[vgm[0]]
    sector = torch.floor((torch.atan2(centres[:, 1], centres[:, 0]) + math.pi) / (math.pi / 4)).long() % 8
    assert torch.bincount(sector, minlength=8).min() > 20  # visible voxels in every 45 deg yaw sector


def test_backends_give_identical_maps():
    """The numba kernels reproduce the torch kernels bit for bit on full-size views: current frame (all three
    scenes, both no-return settings) and carry-over of its map under random yaw-only motions."""
    camera = Camera(CameraConfig())
    n = 16
    for kind, seed in (("cluttered", 32), ("forest", 33), ("corridor", 34)):
        _, position, local_rotation, origin, camera_rotation, depth = _random_views(kind, n, seed, camera)
        for free in (True, False):
            maps = []
            for backend in ("torch", "numba"):
                grid = Grid(GridConfig(free_on_no_return=free, backend=backend))
                assert grid.backend == backend
                current = current_visibility(grid, depth, camera, origin, camera_rotation, position, local_rotation)
                g = torch.Generator().manual_seed(seed)
                rotation = yaw_rotation(_heading((2 * torch.rand(n, generator=g) - 1) * math.pi))
                moved = position + torch.randn(n, 3, generator=g)
                carried = carry_visibility(grid, current, position, local_rotation, moved, rotation)
                maps.append((current, carried))
            assert maps[0][0].sum() > 50 * n and maps[0][1].any()
            assert torch.equal(maps[0][0], maps[1][0]) and torch.equal(maps[0][1], maps[1][1])


def test_numba_walk_never_leaves_its_env_block():
    """A walk told to take more steps than fit in the grid (as a measure-zero end tie could) stops at the grid
    face: no store outside the env's own voxels (the kernel writes without bounds checks)."""
    from mad.sim.gridmap_cpu import mark_segments

    shape = (4, 3, 2)
    n, v = 2, 24
    # env 1, ray from voxel (1, 2, 1) stepping +x (stride Y * Z = 6) for 10 steps: only ix = 1, 2, 3 fit
    index = torch.tensor([[0.0], [v + (1 * 3 + 2) * 2 + 1.0]])
    total = torch.tensor([[-1.0], [10.0]])
    far = torch.full((n, 1), 1e20)
    first_x, gap_x = torch.zeros(n, 1), torch.full((n, 1), 0.1)
    stride_z, delta_x, delta_y = torch.ones(n, 1), torch.full((n, 1), 5.0), torch.full((n, 1), 1.0)  # +6, +2, +1
    constants = (first_x, far, far, gap_x, far, far, stride_z, delta_x, delta_y)
    marks = mark_segments(index, total, constants, shape)
    assert marks.shape == (n, v) and not marks[0].any()
    assert marks[1].nonzero()[:, 0].tolist() == [(ix * 3 + 2) * 2 + 1 for ix in (1, 2, 3)]


def test_backend_selection():
    assert Grid(GridConfig()).backend == "numba"  # auto on CPU
    assert Grid(GridConfig(backend="torch")).backend == "torch"
    tall = GridConfig(z_range=(-8.0, 8.0), voxel_size=0.2, history="anchors")  # 80 levels: beyond a carry word
    assert Grid(tall).backend == "torch"
    with pytest.raises(ConfigError, match="at most 62 levels"):
        Grid(dataclasses.replace(tall, backend="numba"))
    with pytest.raises(ConfigError, match=r"grid\.z_range.*64 cells high"):
        dataclasses.replace(tall, history="exact")
    with pytest.raises(ConfigError, match=r"grid\.history_extent"):
        GridConfig(history_extent=12.0)  # the default grid reaches 6.4 m from the drone: at least 13.1 m
    with pytest.raises(ConfigError, match=r"grid\.history_cells"):
        GridConfig(history_cells=0)
    with pytest.raises(ConfigError, match=r"grid\.history"):
        GridConfig(history="paper")
    with pytest.raises(ConfigError, match=r"grid\.backend"):
        GridConfig(backend="cuda")


# --------------------------------------------------------------------------------------------------- packing
@pytest.mark.parametrize("v", [4000, 13, 8, 1])
def test_pack_round_trip(v):
    g = torch.Generator().manual_seed(v)
    mask = torch.rand(5, v, generator=g) < 0.4
    packed = pack(mask)
    assert packed.dtype == torch.uint8 and packed.shape == (5, -(-v // 8))
    assert torch.equal(unpack(packed, v), mask)
    expected = np.packbits(mask.numpy(), axis=-1, bitorder="little")
    assert np.array_equal(packed.numpy(), expected)
    if v == 4000:
        assert packed.shape[1] == 500
