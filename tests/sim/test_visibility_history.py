"""Visibility history (``grid.history``): the exact rule against a brute-force oracle, its hover and straight-flight
properties, and the two backends; the paper's anchor rule is tested in test_gridmap.py and test_rollout.py.

The oracle keeps every pixel segment of the episode in the world frame (float64) and, for the current pose, tests
each against each voxel with an exact segment / box test: a voxel *must* be visible when a remembered segment
meets it shrunk by TIE, and *may* be when one meets it grown by the stated tolerance (one history-cell diagonal)
plus TIE. "Remembered" is the segment clipped to every window the history has held since it was observed
(``ExactHistory.window``), which is how the history forgets space it has left; the rollouts here stay far enough
from their starts that only the window moves below exercise it.
"""

from __future__ import annotations

import math

import pytest
import torch
from grid_oracles import segment_box, voxel_centres  # tests/sim is on sys.path

from mad.sim.camera import Camera, CameraConfig
from mad.sim.frames import body_rotation, yaw_rotation
from mad.sim.gridmap import Grid, GridConfig
from mad.sim.scene import SceneConfig, generate_scene
from mad.sim.visibility_history import AnchorHistory, ExactHistory, make_history, restart_update

F64 = torch.float64
TIE = 2e-4  # metres: measure-zero ties, and the history's segment ends (at most 1e-4 m short)
BACKENDS = pytest.mark.parametrize("backend", ["torch", "numba"])


def _heading(yaw: torch.Tensor) -> torch.Tensor:
    return torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)


def _world_segments(camera: Camera, depth, origin, rotation):
    """(start [n, 3], end [n, P, 3]) world-frame pixel segments, float64 (no return: to the range limit)."""
    d = depth.reshape(depth.shape[0], -1).double().clamp(max=camera.cfg.max_range)
    directions = torch.einsum("nij,pj->npi", rotation.double(), camera.pixel_directions.double())
    return origin.double(), origin.double()[:, None] + d[..., None] * directions


def _clip(start, end, low, high):
    """Segments start [3] -> end [R, 3] clipped to the box [low, high]: (start' [R', 3], end' [R', 3])."""
    d = end - start
    safe = torch.where(d.abs() < 1e-300, torch.full_like(d, 1e-300), d)
    t_a, t_b = (low - start) / safe, (high - start) / safe
    enter = torch.minimum(t_a, t_b).amax(-1).clamp_min(0.0)
    leave = torch.maximum(t_a, t_b).amin(-1).clamp_max(1.0)
    keep = enter <= leave
    return start + enter[keep, None] * d[keep], start + leave[keep, None] * d[keep]


def _oracle(grid: Grid, tolerance: float, segments, position, rotation):
    """(must [V], may [V]) bool: voxels of the local grid (pose ``position`` [3], ``rotation`` [3, 3]) that a
    remembered world segment (list of (start [R, 3], end [R, 3])) meets, shrunk by TIE / grown by the tolerance."""
    centres = voxel_centres(grid.cfg)
    half = grid.voxel_size / 2
    boxes = {
        "must": (centres - half + TIE, centres + half - TIE),
        "may": (centres - half - tolerance - TIE, centres + half + tolerance + TIE),
    }
    out = {key: torch.zeros(grid.n_voxels, dtype=torch.bool) for key in boxes}
    r, p = rotation.double(), position.double()
    start, end = (torch.cat(part) for part in zip(*segments, strict=True))
    local_start, local_end = (start - p) @ r, (end - p) @ r  # world -> local: R^T (x - p)
    for i in range(0, local_start.shape[0], 64):
        for key, (low, high) in boxes.items():
            out[key] |= segment_box(local_start[i : i + 64], local_end[i : i + 64], low, high).any(0)
    return out["must"], out["may"]


def _flight(kind: str, seed: int, n: int, steps: int, camera: Camera):
    """Scripted flights, one per env: speed 1-10 m/s, yaw turns, climbs and descents, tilted bodies; env 0 starts
    a new episode (elsewhere) at step steps // 2. Yields (step, reset ids, depth, camera origin, camera rotation,
    position, local rotation)."""
    g = torch.Generator().manual_seed(seed)
    scene = generate_scene(SceneConfig(kind=kind), n, g, torch.device("cpu"))
    speed = torch.linspace(1.0, 10.0, n)
    yaw_rate = (2 * torch.rand(n, generator=g) - 1) * 2.0  # rad/s
    climb = (2 * torch.rand(n, generator=g) - 1) * 2.0  # m/s
    yaw = (2 * torch.rand(n, generator=g) - 1) * math.pi
    position = scene.start + torch.tensor([0.0, 0.0, 1.0])
    mount = camera.sample_mount(n, g)
    dt = 1 / 30
    for step in range(steps):
        reset = torch.arange(n) if step == 0 else torch.zeros(0, dtype=torch.long)
        if step == steps // 2:
            position[0] = position[0] + torch.tensor([-2.0, 3.0, 0.5])
            yaw[0] += 2.0
            reset = torch.tensor([0])
        heading = _heading(yaw)
        tilt = 3.0 * (2 * torch.rand(n, 3, generator=g) - 1)
        thrust = torch.tensor([0.0, 0.0, 9.81]) + tilt
        origin, camera_rotation = camera.pose(position, body_rotation(thrust, heading), mount)
        depth = camera.render(scene, origin, camera_rotation)
        yield step, reset, depth, origin, camera_rotation, position.clone(), yaw_rotation(heading)
        velocity = torch.cat([speed[:, None] * heading, climb[:, None]], -1)
        position = position + velocity * dt
        yaw = yaw + yaw_rate * dt


@pytest.mark.parametrize(("kind", "seed", "extent"), [("cluttered", 3, 25.6), ("forest", 4, 14.0)])
@BACKENDS
def test_exact_history_matches_the_brute_force_oracle(kind, seed, extent, backend):
    """Zero disagreements beyond ties and the stated tolerance at every checked step of flights at 1-10 m/s with
    yaw turns, climbs and a reset; the 14 m window moves many times (and forgets) along the way."""
    camera = Camera(CameraConfig(height=6, width=12))
    grid = Grid(GridConfig(backend=backend, history_extent=extent))
    history = make_history(grid, 3)
    assert isinstance(history, ExactHistory)
    tolerance = math.sqrt(3.0) * history.cell
    remembered: list[list] = [[] for _ in range(3)]  # per env: [start, end, window low, window high] per frame
    moves, checked, extra, exact_count = 0, 0, 0, 0
    for step, reset, depth, origin, camera_rotation, position, rotation in _flight(kind, seed, 3, 36, camera):
        for env in reset.tolist():
            remembered[env] = []
        history.reset(reset)
        before = history.origin.clone()
        visible = history.update(depth, camera, origin, camera_rotation, position, rotation)
        moves += int((history.origin != before).any(-1).sum()) if step else 0
        low, high = history.window()
        start, end = _world_segments(camera, depth, origin, camera_rotation)
        for env in range(3):
            for frame in remembered[env]:  # what the moved window still holds
                frame[2], frame[3] = torch.maximum(frame[2], low[env]), torch.minimum(frame[3], high[env])
            remembered[env].append([start[env], end[env], low[env].clone(), high[env].clone()])
        if step % 12 != 11:
            continue
        for env in range(3):
            segments = [_clip(s, e, lo, hi) for s, e, lo, hi in remembered[env]]
            must, may = _oracle(grid, tolerance, segments, position[env], rotation[env])
            got = visible[env]
            assert (must <= got).all(), f"step {step} env {env}: {int((must & ~got).sum())} missed voxels"
            assert (got <= may).all(), f"step {step} env {env}: {int((got & ~may).sum())} voxels beyond tolerance"
            checked += 1
            extra += int((got & ~must).sum())
            exact_count += int(must.sum())
    assert checked == 9 and exact_count > 9 * 200
    assert moves >= (10 if extent < 20 else 2)
    assert extra < 0.15 * exact_count  # the tolerance band is a thin shell (~7 % here), not a dilation of the map


@BACKENDS
def test_hover_keeps_the_exact_map_unchanged(backend):
    camera = Camera(CameraConfig())
    grid = Grid(GridConfig(backend=backend))
    flight = _flight("cluttered", 5, 2, 1, camera)
    _, reset, depth, origin, camera_rotation, position, rotation = next(flight)
    history = make_history(grid, 2)
    history.reset(reset)
    maps = [history.update(depth, camera, origin, camera_rotation, position, rotation) for _ in range(20)]
    assert maps[0].sum() > 500
    assert all(torch.equal(m, maps[0]) for m in maps)


@BACKENDS
def test_flight_that_sees_nothing_new_moves_the_map_without_growth(backend):
    """After one observed frame, the camera returns nothing (NaN pixels mark nothing): a flight of whole voxels
    along the local x axis shifts the map exactly; fractional moves out and back restore it exactly. The paper's
    anchor rule, on the same flight, grows by hundreds of voxels."""
    camera = Camera(CameraConfig())
    grid = Grid(GridConfig(backend=backend))
    anchors = Grid(GridConfig(backend=backend, history="anchors"))
    _, reset, depth, origin, camera_rotation, position, rotation = next(_flight("forest", 6, 2, 1, camera))
    exact, paper = make_history(grid, 2), make_history(anchors, 2)
    assert isinstance(paper, AnchorHistory)
    for history in (exact, paper):
        history.reset(reset)
    first = exact.update(depth, camera, origin, camera_rotation, position, rotation)
    first_paper = paper.update(depth, camera, origin, camera_rotation, position, rotation)
    blind = torch.full_like(depth, math.nan)
    forward = rotation[:, :, 0] * grid.voxel_size  # one voxel along local x, in the world frame
    nx, ny, nz = grid.shape
    for k in range(1, 4):
        moved = position + k * forward
        view = exact.update(blind, camera, origin, camera_rotation, moved, rotation).view(2, nx, ny, nz)
        expected = first.view(2, nx, ny, nz)[:, k:]
        assert torch.equal(view[:, : nx - k], expected), f"shift by {k} voxels"
    offsets = [0.13, 0.31, 0.52, 0.77, 0.52, 0.31, 0.13, 0.0]  # metres along local x, out and back
    counts = []
    for offset in offsets:
        moved = position + offset * rotation[:, :, 0] + torch.tensor([0.0, 0.0, 0.5 * offset])
        view = exact.update(blind, camera, origin, camera_rotation, moved, rotation)
        paper_view = paper.update(blind, camera, origin, camera_rotation, moved, rotation)
        counts.append((int(view.sum()), int(paper_view.sum())))
    assert torch.equal(view, first)  # back at the first pose: the same map
    assert counts[-1][0] == int(first.sum())
    assert counts[-1][1] > int(first_paper.sum()) + 200  # the anchor rule grew without observing anything


def test_backends_give_identical_histories():
    camera = Camera(CameraConfig())
    maps = {}
    for backend in ("torch", "numba"):
        grid = Grid(GridConfig(backend=backend, history_extent=14.0))
        history = make_history(grid, 4)
        out = []
        for _, reset, depth, origin, camera_rotation, position, rotation in _flight("cluttered", 7, 4, 40, camera):
            history.reset(reset)
            out.append(history.update(depth, camera, origin, camera_rotation, position, rotation))
        maps[backend] = torch.stack(out)
    assert maps["torch"].sum() > 40 * 4 * 500
    assert torch.equal(maps["torch"], maps["numba"])


def test_update_of_a_subset_matches_the_full_batch():
    """``update(..., ids)`` (the env's reset path) gives the rows the full-batch update gives, and leaves the
    other envs' histories untouched."""
    camera = Camera(CameraConfig(height=9, width=16))
    grid = Grid(GridConfig())
    full, part = make_history(grid, 3), make_history(grid, 3)
    ids = torch.tensor([2, 0])
    for _, reset, depth, origin, camera_rotation, position, rotation in _flight("forest", 8, 3, 12, camera):
        full.reset(reset)
        part.reset(reset)
        expected = full.update(depth, camera, origin, camera_rotation, position, rotation)
        got = part.update(depth[ids], camera, origin[ids], camera_rotation[ids], position[ids], rotation[ids], ids)
        assert torch.equal(got, expected[ids])
    assert torch.equal(part.words[ids], full.words[ids]) and not part.words[1].any()


def test_restart_in_one_call_matches_update_reset_update():
    """The env's step with new episodes (rows [:n] every env's last frame, rows [n:] the new episodes' first
    frames): the exact history's one-call ``restart`` gives what update, reset and update of the subset give."""
    camera = Camera(CameraConfig(height=9, width=16))
    grid = Grid(GridConfig())
    fused, reference = make_history(grid, 3), make_history(grid, 3)
    views = list(_flight("forest", 9, 6, 10, camera))  # envs 3-5 provide the new episodes' frames
    for step, _, depth, origin, camera_rotation, position, rotation in views:
        if step == 0:
            for history in (fused, reference):
                history.reset(torch.arange(3))
        if step % 3 != 2:
            frame = (depth[:3], camera, origin[:3], camera_rotation[:3], position[:3], rotation[:3])
            assert torch.equal(fused.update(*frame), reference.update(*frame))
            continue
        restart = torch.tensor([2, 0])
        rows = torch.tensor([0, 1, 2, 3, 5])
        frame = (depth[rows], camera, origin[rows], camera_rotation[rows], position[rows], rotation[rows])
        got = fused.restart(restart, *frame)
        expected = restart_update(reference, restart, *frame)
        assert got.shape == (5, grid.n_voxels) and torch.equal(got, expected)
        assert torch.equal(fused.words, reference.words) and torch.equal(fused.origin, reference.origin)
