"""Depth camera: analytic renderer vs a brute-force sphere tracer, culling, intrinsics, analytic depths."""

from __future__ import annotations

import math

import pytest
import torch

from mad.sim import tensors
from mad.sim.camera import Camera, CameraConfig
from mad.sim.frames import euler_to_matrix
from mad.sim.geometry import Boxes, Cylinders, Spheres, ground_ray_hit
from mad.sim.scene import Scene, SceneConfig, generate_scene

F64 = torch.float64
CPU = torch.device("cpu")


def sphere_trace(scene: Scene, origin, directions, max_range, iters=300, eps=1e-7):
    """Z-depth by sphere tracing the exact scene SDF (float64) along rays with unit forward component.

    Returns (depth [n, R], converged [n, R]); depth is max_range for rays that leave the range.
    """
    scene = tensors.cast(scene, F64)
    origin, directions = origin.double(), directions.double()
    length = directions.norm(dim=-1)
    t = torch.zeros(directions.shape[:2], dtype=F64)
    for _ in range(iters):
        dist = scene.sdf(origin[:, None] + t[..., None] * directions)
        active = (dist > eps) & (t < max_range)
        if not active.any():
            break
        t = torch.where(active, t + dist.clamp_min(0.0) / length, t)
    dist = scene.sdf(origin[:, None] + t[..., None] * directions)
    converged = (dist <= eps) | (t >= max_range)
    return torch.where(t < max_range, t, max_range), converged


def unculled_depth(camera: Camera, scene: Scene, origin, rotation):
    """The same analytic intersection over every obstacle (no culling): the reference for the culling step."""
    directions = torch.einsum("ij,nkj->nik", camera.pixel_directions, rotation)
    t = ground_ray_hit(origin, directions, scene.ground_height)
    for family in scene.families:
        if family.count:
            t = torch.minimum(t, family.ray_hit(origin, directions).amin(-1))
    t = torch.where(t < camera.cfg.max_range, t, camera.cfg.max_range)
    return t.reshape(-1, camera.cfg.height, camera.cfg.width)


def _free_poses(scene: Scene, g: torch.Generator, near=(0.3, 3.0), jitter=(0.6, 0.4, 0.6), n_tries: int = 300):
    """Random camera poses in free space: clearance ``near[0]`` to any solid and less than ``near[1]`` to an
    obstacle, aimed at the closest obstacle's nearest point with uniform (yaw, pitch, roll) jitter of ``jitter``."""
    n = scene.n_envs
    low, high = scene.arena_low.clone(), scene.arena_high.clone()
    high[:, 2] = torch.minimum(high[:, 2], torch.full_like(high[:, 2], 7.0))
    origin = scene.start.clone()
    found = torch.zeros(n, dtype=torch.bool)
    for _ in range(n_tries):
        candidate = low + (high - low) * torch.rand(n, 3, generator=g)
        closest = scene.obstacle_sdf(candidate[:, None])[:, 0].amin(-1)
        ok = (scene.sdf(candidate[:, None])[:, 0] > near[0]) & (closest < near[1]) & ~found
        origin[ok] = candidate[ok]
        found |= ok
    assert found.all()
    closest = scene.obstacle_sdf(origin[:, None])[:, 0].argmin(-1)
    nearest = scene.obstacle_nearest(origin[:, None])[torch.arange(n), 0, closest]
    look = nearest - origin

    def noise(scale):
        return scale * (torch.rand(n, generator=g) - 0.5)

    yaw = torch.atan2(look[:, 1], look[:, 0]) + noise(jitter[0])
    pitch = torch.atan2(-look[:, 2], look[:, :2].norm(dim=-1)) + noise(jitter[1])
    return origin, euler_to_matrix(noise(jitter[2]), pitch, yaw)


SCENES = [
    pytest.param(SceneConfig(kind="cluttered", n_obstacles=12, length=10.0, width=6.0), id="cluttered"),
    pytest.param(SceneConfig(kind="forest", sparsity=10.0, length=10.0, width=6.0), id="forest"),
    pytest.param(SceneConfig(kind="corridor"), id="corridor"),
]


@pytest.mark.parametrize("scene_cfg", SCENES)
def test_render_matches_sphere_tracing(scene_cfg, device):
    g = torch.Generator().manual_seed(0)
    n = 4
    scene = generate_scene(scene_cfg, n, g, CPU)
    camera = Camera(CameraConfig(height=9, width=16, max_range=6.0))
    origin, rotation = _free_poses(scene, g)
    if scene_cfg.kind == "corridor":  # look along the corridor from inside it
        origin = scene.start + torch.tensor([[2.0, 0.0, 0.0]]) * torch.arange(n)[:, None]
        origin = origin + torch.tensor([0.0, 0.0, 0.3]) * torch.rand(n, 1, generator=g)
        rotation = euler_to_matrix(
            torch.zeros(n), 0.2 * (torch.rand(n, generator=g) - 0.5), 0.6 * (torch.rand(n, generator=g) - 0.5)
        )
    on_device = Camera(camera.cfg, device)
    depth = on_device.render(tensors.to(scene, device), origin.to(device), rotation.to(device))
    assert depth.device.type == device.type
    depth = depth.cpu()
    assert depth.shape == (n, 9, 16) and depth.dtype == torch.float32
    assert (depth >= 0).all() and (depth <= camera.cfg.max_range).all()

    directions = torch.einsum("ij,nkj->nik", camera.pixel_directions, rotation)
    ref, converged = sphere_trace(scene, origin, directions, camera.cfg.max_range)
    ref = ref.reshape(depth.shape).float()
    converged = converged.reshape(depth.shape)
    hits = (ref < camera.cfg.max_range) & (depth < camera.cfg.max_range) & converged
    no_return = (ref >= camera.cfg.max_range) & converged
    assert hits.float().mean() > 0.2  # the scene is actually in view
    torch.testing.assert_close(depth[hits], ref[hits], atol=1e-3, rtol=0)
    assert (depth[no_return] == camera.cfg.max_range).all()
    # The tracer stops within eps of a surface, so it may report a grazing "hit" on a ray that just misses:
    # such pixels, and unconverged ones, must be rare silhouette pixels.
    assert (hits | no_return).float().mean() > 0.97


@pytest.mark.parametrize("scene_cfg", SCENES)
def test_culling_does_not_change_depth(scene_cfg, device):
    g = torch.Generator().manual_seed(1)
    n = 8
    scene = generate_scene(scene_cfg, n, g, CPU)
    camera = Camera(CameraConfig(max_range=5.0))  # the default 18 x 32 image
    poses = [
        _free_poses(scene, g),  # aimed at an obstacle
        _free_poses(scene, g, near=(0.05, 0.4), jitter=(2.0, 1.0, 1.0)),  # very close: obstacles span the edges
        _free_poses(scene, g, near=(0.3, 6.0), jitter=(2 * math.pi, 1.6, 0.6)),  # any direction
    ]
    on_device, scene_on_device = Camera(camera.cfg, device), tensors.to(scene, device)
    for origin, rotation in poses:
        depth = on_device.render(scene_on_device, origin.to(device), rotation.to(device)).cpu()
        reference = unculled_depth(camera, scene, origin, rotation)
        # The renderer rebuilds each ray from its pixel index (a different float32 rounding of the direction);
        # at grazing incidence the sqrt of a near-zero discriminant magnifies that to ~1e-3 m. A culled obstacle
        # would differ by its depth gap instead.
        torch.testing.assert_close(depth, reference, atol=2e-3, rtol=0)


def test_culling_with_obstacles_just_beyond_range_and_behind():
    # Spheres whose surface is just inside / just outside the range, beside and behind the camera.
    centers = torch.tensor([[[5.3, 0.0, 2.0], [5.7, 0.0, 2.0], [-1.0, 0.0, 2.0], [3.0, 2.95, 2.0], [3.0, -4.2, 2.0]]])
    spheres = Spheres(centers, torch.tensor([[0.5, 0.5, 0.8, 0.4, 0.4]]), torch.ones(1, 5, dtype=torch.bool))
    scene = _scene(spheres=spheres, ground=-50.0)
    camera = Camera(CameraConfig(height=18, width=32, max_range=5.0))
    origin = torch.tensor([[0.0, 0.0, 2.0]])
    depth = camera.render(scene, origin, torch.eye(3)[None])
    torch.testing.assert_close(depth, unculled_depth(camera, scene, origin, torch.eye(3)[None]), atol=1e-6, rtol=0)
    assert depth.min() < 5.0  # the sphere at 5.3 - 0.5 = 4.8 m is seen


def test_culling_keeps_tall_cylinders_seen_from_above():
    # A camera high above the range of a cylinder's slice, looking down onto its top cap.
    cyl = Cylinders(
        torch.tensor([[[3.0, 0.0]]]),
        torch.tensor([[0.5]]),
        torch.tensor([[[0.0, 8.0]]]),
        torch.ones(1, 1, dtype=torch.bool),
    )
    scene = _scene(cylinders=cyl)
    camera = Camera(CameraConfig(height=9, width=15, max_range=5.0))
    origin = torch.tensor([[3.0, 0.0, 11.0]])
    down = euler_to_matrix(torch.zeros(1), torch.full((1,), math.pi / 2), torch.zeros(1))  # look straight down
    depth = camera.render(scene, origin, down)
    assert depth[0, 4, 7] == pytest.approx(3.0, abs=1e-5)
    torch.testing.assert_close(depth, unculled_depth(camera, scene, origin, down))


@pytest.mark.parametrize(
    ("height", "width", "hfov", "vfov"), [(18, 32, 87.0, 58.0), (9, 15, 60.0, 40.0), (7, 4, 30.0, 120.0)]
)
def test_pixel_directions_project_to_pixel_centres(height, width, hfov, vfov):
    camera = Camera(CameraConfig(height=height, width=width, hfov_deg=hfov, vfov_deg=vfov))
    d = camera.pixel_directions.double()  # [H*W, 3] FLU camera frame
    assert torch.equal(d[:, 0], torch.ones(len(d), dtype=F64))
    optical = torch.stack([-d[:, 1], -d[:, 2], d[:, 0]], -1)  # OpenCV: x right, y down, z forward
    uvw = optical @ camera.intrinsic_matrix.double().T
    uv = uvw[:, :2] / uvw[:, 2:]
    rows, cols = torch.meshgrid(torch.arange(height), torch.arange(width), indexing="ij")
    expected = torch.stack([cols.reshape(-1) + 0.5, rows.reshape(-1) + 0.5], -1).double()
    torch.testing.assert_close(uv, expected, atol=1e-5, rtol=0)
    # the image edges are at the field of view
    assert camera.fx == pytest.approx((width / 2) / math.tan(math.radians(hfov) / 2))
    assert camera.fy == pytest.approx((height / 2) / math.tan(math.radians(vfov) / 2))
    # row 0 looks up, column 0 looks left
    assert d[0, 1] > 0 and d[0, 2] > 0


def _scene(spheres=None, boxes=None, cylinders=None, ground=0.0, n=1):
    spheres = spheres or Spheres(torch.zeros(n, 0, 3), torch.zeros(n, 0), torch.zeros(n, 0, dtype=torch.bool))
    boxes = boxes or Boxes(
        torch.zeros(n, 0, 3), torch.zeros(n, 0, 3), torch.zeros(n, 0, 3, 3), torch.zeros(n, 0, dtype=torch.bool)
    )
    cylinders = cylinders or Cylinders(
        torch.zeros(n, 0, 2), torch.zeros(n, 0), torch.zeros(n, 0, 2), torch.zeros(n, 0, dtype=torch.bool)
    )
    return Scene(
        spheres,
        boxes,
        cylinders,
        torch.full((n,), ground),
        torch.zeros(n, 3),
        torch.zeros(n, 3),
        torch.full((n, 3), -100.0),
        torch.full((n, 3), 100.0),
    )


def _ray_sphere_depth(direction, origin, center, radius):
    """Smallest t >= 0 with |origin + t d - c| = r (float64, analytic quadratic)."""
    oc = origin - center
    a = direction @ direction
    b = 2 * direction @ oc
    c = oc @ oc - radius**2
    return float((-b - math.sqrt(b * b - 4 * a * c)) / (2 * a))


@pytest.mark.parametrize(("height", "width"), [(9, 15), (8, 16)])
def test_sphere_straight_ahead(height, width):
    distance, radius, z = 3.0, 0.5, 2.0
    spheres = Spheres(
        torch.tensor([[[distance, 0.0, z]]]), torch.tensor([[radius]]), torch.ones(1, 1, dtype=torch.bool)
    )
    scene = _scene(spheres=spheres)
    camera = Camera(CameraConfig(height=height, width=width, max_range=5.0))
    origin = torch.tensor([[0.0, 0.0, z]])
    depth = camera.render(scene, origin, torch.eye(3)[None])
    rows = [height // 2] if height % 2 else [height // 2 - 1, height // 2]
    cols = [width // 2] if width % 2 else [width // 2 - 1, width // 2]
    for i in rows:
        for j in cols:
            d = camera.pixel_directions.double().reshape(height, width, 3)[i, j]
            expected = _ray_sphere_depth(
                d, torch.tensor([0.0, 0.0, z], dtype=F64), torch.tensor([distance, 0.0, z], dtype=F64), radius
            )
            assert depth[0, i, j].item() == pytest.approx(expected, abs=1e-5)
            assert distance - radius <= expected < distance - radius + 0.1  # near-axial rays
    if height % 2 and width % 2:
        assert depth[0, height // 2, width // 2].item() == pytest.approx(distance - radius, abs=1e-6)
    # the sphere occludes the ground behind it; the upper corners see nothing
    assert depth[0, 0, 0] == camera.cfg.max_range


def test_ground_depth_and_no_return():
    camera = Camera(CameraConfig(height=9, width=16, max_range=5.0))
    scene = _scene(ground=0.5, n=2)
    origin = torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 2.0]])
    up = euler_to_matrix(torch.zeros(1), torch.full((1,), -1.2), torch.zeros(1))
    down = euler_to_matrix(torch.zeros(1), torch.full((1,), 1.0), torch.zeros(1))
    depth = camera.render(scene, origin, torch.cat([up, down]))
    assert (depth[0] == 5.0).all()  # looking up: nothing within range
    dirs = camera.pixel_directions @ down[0].T  # world directions
    expected = torch.where(dirs[:, 2] < 0, 1.5 / (-dirs[:, 2]), math.inf).clamp_max(5.0)
    torch.testing.assert_close(depth[1].reshape(-1), expected, atol=1e-5, rtol=1e-6)
    assert (depth[1] < 5.0).any()
