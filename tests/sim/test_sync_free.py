"""The sync-free kernels (``sync_free=True``, the env's choice on GPUs): the outputs of the culled kernels, with no
operation that reads a device value on the host (:class:`mad.utils.host_sync.HostSyncCounter`)."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from mad.sim import tensors
from mad.sim.camera import Camera, CameraConfig
from mad.sim.frames import body_rotation, yaw_rotation
from mad.sim.geometry import ground_ray_hit
from mad.sim.gridmap import Grid, GridConfig, current_visibility, occupancy
from mad.sim.scene import SceneConfig, generate_scene
from mad.sim.visibility_history import LEVELS, _shifted, _shifted_all, make_history
from mad.utils.host_sync import HostSyncCounter

CPU = torch.device("cpu")
KINDS = ["cluttered", "forest", "corridor"]
SEEDS = {"cluttered": 1, "forest": 2, "corridor": 3}


def _heading(yaw: torch.Tensor) -> torch.Tensor:
    return torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)


def _views(kind: str, n: int, camera: Camera):
    """Scene and drone / camera poses near each env's start, heading anywhere, tilted; the rendered depth."""
    g = torch.Generator().manual_seed(SEEDS[kind])
    scene = generate_scene(SceneConfig(kind=kind), n, g, CPU)
    position = scene.start + torch.tensor([4.0, 0.0, 1.0]) * torch.rand(n, 3, generator=g)
    heading = _heading((2 * torch.rand(n, generator=g) - 1) * math.pi)
    thrust = torch.tensor([0.0, 0.0, 9.81]) + 4 * (2 * torch.rand(n, 3, generator=g) - 1)
    origin, camera_rotation = camera.pose(position, body_rotation(thrust, heading), camera.sample_mount(n, g))
    return scene, position, yaw_rotation(heading), origin, camera_rotation


def _on(device, *values):
    return [tensors.to(v, device) if dataclasses.is_dataclass(v) else v.to(device) for v in values]


@pytest.mark.parametrize("kind", KINDS)
def test_render_casts_every_pixel_against_every_obstacle_without_host_reads(kind, device):
    cfg = CameraConfig()
    scene, _, _, origin, rotation = _views(kind, 6, Camera(cfg))
    scene, origin, rotation = _on(device, scene, origin, rotation)
    sync_free = Camera(cfg, device, sync_free=True)
    with HostSyncCounter() as syncs:
        depth = sync_free.render(scene, origin, rotation)
    assert syncs.total == 0, syncs.counts
    camera = Camera(cfg, device)
    directions = torch.einsum("ij,nkj->nik", camera.pixel_directions, rotation)
    ground = ground_ray_hit(origin, directions, scene.ground_height)
    reference = ground
    for family in scene.families:
        if family.count:
            reference = torch.minimum(reference, family.ray_hit(origin, directions).amin(-1))
    reference = reference.clamp_max(cfg.max_range).reshape(depth.shape)
    assert torch.equal(depth, reference)
    assert (reference < ground.clamp_max(cfg.max_range).reshape(depth.shape)).float().mean() > 0.05  # obstacles in view
    # the culled renderer rebuilds rays from pixel indices (other float32 rounding; see test_camera)
    torch.testing.assert_close(depth, camera.render(scene, origin, rotation), atol=2e-3, rtol=0)


@pytest.mark.parametrize("kind", KINDS)
def test_occupancy_over_every_tile_equals_the_culled_one_without_host_reads(kind, device):
    scene, position, rotation, _, _ = _views(kind, 6, Camera(CameraConfig()))
    scene, position, rotation = _on(device, scene, position, rotation)
    grid = Grid(GridConfig(), device, sync_free=True)
    with HostSyncCounter() as syncs:
        got = occupancy(grid, scene, position, rotation)
    assert syncs.total == 0, syncs.counts
    expected = occupancy(Grid(GridConfig(), device), scene, position, rotation)
    assert expected.sum() > 100 and torch.equal(got, expected)


@pytest.mark.parametrize("kind", KINDS)
def test_current_visibility_of_the_static_walk_equals_the_trimmed_one_without_host_reads(kind, device):
    camera_cfg = CameraConfig(height=9, width=16)
    scene, position, rotation, origin, camera_rotation = _views(kind, 4, Camera(camera_cfg))
    scene, position, rotation, origin, camera_rotation = _on(device, scene, position, rotation, origin, camera_rotation)
    camera = Camera(camera_cfg, device)
    frame = (camera.render(scene, origin, camera_rotation), camera, origin, camera_rotation, position, rotation)
    grid = Grid(GridConfig(backend="torch"), device, sync_free=True)
    with HostSyncCounter() as syncs:
        got = current_visibility(grid, *frame)
    assert syncs.total == 0, syncs.counts
    expected = current_visibility(Grid(GridConfig(backend="torch"), device), *frame)
    assert expected.sum() > 200 and torch.equal(got, expected)


def test_sync_free_grids_choose_the_torch_kernels():
    assert Grid(GridConfig(), CPU, sync_free=True).backend == "torch"
    assert Grid(GridConfig(), CPU).backend == "numba"


@pytest.mark.parametrize("history", ["exact", "anchors"])
def test_history_over_a_fast_flight_equals_the_culled_one_without_host_reads(history, device):
    """A 10 m/s turning, climbing flight in a window of 14 m, so that the exact history moves its windows (by
    whole cells, bits shifted) every few steps: the same maps step by step, and no host read in any update."""
    cfg = GridConfig(backend="torch", history=history, history_extent=14.0)
    camera = Camera(CameraConfig(height=9, width=16), device)
    n, steps, dt = 3, 24, 1 / 30
    g = torch.Generator().manual_seed(5)
    scene = tensors.to(generate_scene(SceneConfig(kind="forest"), n, g, CPU), device)
    position = scene.start + torch.tensor([0.0, 0.0, 1.0], device=device)
    velocity = torch.tensor([[10.0, 0.0, 0.0], [7.0, 7.0, 1.5], [-6.0, 8.0, -1.0]], device=device)
    yaw = torch.tensor([0.0, 0.7, 2.0], device=device)
    mount = camera.sample_mount(n, torch.Generator(device).manual_seed(0))
    histories = {free: make_history(Grid(cfg, device, sync_free=free), n) for free in (False, True)}
    for history_map in histories.values():
        history_map.reset(torch.arange(n, device=device))
    origins = []
    for _ in range(steps):
        heading = _heading(yaw)
        thrust = torch.tensor([0.0, 0.0, 9.81], device=device).expand(n, 3)
        origin, camera_rotation = camera.pose(position, body_rotation(thrust, heading), mount)
        frame = (
            camera.render(scene, origin, camera_rotation),
            camera,
            origin,
            camera_rotation,
            position,
            yaw_rotation(heading),
        )
        expected = histories[False].update(*frame)
        with HostSyncCounter() as syncs:
            got = histories[True].update(*frame)
        assert syncs.total == 0, syncs.counts
        assert torch.equal(got, expected)
        if history == "exact":
            assert torch.equal(histories[True].words, histories[False].words)
            origins.append(histories[True].origin.clone())
        position = position + velocity * dt
        yaw = yaw + 0.8 * dt
    if history == "exact":
        moves = (torch.stack(origins).diff(dim=0) != 0).any(-1).sum()
        assert moves >= 6  # the windows did move


@given(
    st.integers(0, 2**31 - 1),
    st.lists(st.tuples(st.integers(-9, 9), st.integers(-9, 9), st.integers(-70, 70)), min_size=1, max_size=5),
)
def test_shifting_all_windows_at_once_matches_one_at_a_time(seed, shifts):
    g = torch.Generator().manual_seed(seed)
    width = 7
    words = torch.randint(-(2**62), 2**62, (len(shifts), width, width), generator=g, dtype=torch.int64)
    words[0, 0, 0] = -1  # every level bit set, the sign bit included
    shift = torch.tensor(shifts, dtype=torch.int64)
    expected = torch.stack([_shifted(w, list(s)) for w, s in zip(words, shifts, strict=True)])
    assert torch.equal(_shifted_all(words, shift), expected)
    assert LEVELS == 64
