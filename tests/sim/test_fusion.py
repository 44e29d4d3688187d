"""The classical fusion reference (mad.sim.fusion): what it marks, what it remembers, the ground plane, resets."""

from __future__ import annotations

import math

import torch

from mad.sim.camera import Camera, CameraConfig
from mad.sim.frames import body_rotation, yaw_rotation
from mad.sim.fusion import HitFusion
from mad.sim.geometry import Boxes, Cylinders, Spheres
from mad.sim.gridmap import Grid, GridConfig, occupancy
from mad.sim.scene import Scene

CPU = torch.device("cpu")


def _scene(n: int) -> Scene:
    """One sphere of radius 1 m at (4, 0, 1.5) over flat ground at z = 0."""
    spheres = Spheres(torch.tensor([[[4.0, 0.0, 1.5]]]).expand(n, 1, 3), torch.ones(n, 1), torch.ones(n, 1).bool())
    boxes = Boxes(torch.zeros(n, 0, 3), torch.zeros(n, 0, 3), torch.zeros(n, 0, 3, 3), torch.zeros(n, 0).bool())
    cylinders = Cylinders(torch.zeros(n, 0, 2), torch.zeros(n, 0), torch.zeros(n, 0, 2), torch.zeros(n, 0).bool())
    low, high = torch.tensor([[-20.0, -20.0, 0.0]]).expand(n, 3), torch.tensor([[20.0, 20.0, 8.0]]).expand(n, 3)
    zeros = torch.zeros(n, 3)
    return Scene(spheres, boxes, cylinders, torch.zeros(n), zeros, zeros, low, high)


def _view(camera: Camera, scene: Scene, position, yaw):
    heading = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
    thrust = torch.tensor([[0.0, 0.0, 9.81]]).expand_as(position)
    mount = torch.eye(3).expand(position.shape[0], 3, 3)
    origin, rotation = camera.pose(position, body_rotation(thrust, heading), mount)
    return camera.render(scene, origin, rotation), origin, rotation, yaw_rotation(heading)


def test_marks_surfaces_remembers_them_and_resets():
    camera, grid = Camera(CameraConfig()), Grid(GridConfig())
    scene = _scene(1)
    fusion = HitFusion(grid, 1)
    position = torch.tensor([[0.0, 0.0, 1.5]])
    depth, origin, rotation, frame = _view(camera, scene, position, torch.tensor([0.0]))
    maps = fusion.update(depth, camera, origin, rotation, position, frame)
    marked = maps["fusion_no_ground"][0]
    truth = occupancy(grid, scene, position, frame)[0]
    centres = grid.centers[marked] + position  # world (yaw 0)
    # every marked voxel holds a hit (on a surface) or the point a voxel behind it: within a voxel diagonal plus a
    # voxel of the sphere or the ground
    surface = torch.minimum((centres - torch.tensor([4.0, 0.0, 1.5])).norm(dim=-1) - 1.0, centres[:, 2])
    assert marked.sum() > 30 and (surface.abs() < 0.4 * math.sqrt(3) + 0.4).all()
    assert (marked & truth).sum() > 0.35 * marked.sum()  # surface voxels: centres on either side of the surface
    # turn away (yaw 1.2 rad: the sphere leaves the 86 deg view but stays in the grid) : the fused map keeps it, at
    # its world place in the new frame; the last frame alone does not see it
    for yaw in (0.6, 1.2):
        depth, origin, rotation, frame = _view(camera, scene, position, torch.tensor([yaw]))
        maps = fusion.update(depth, camera, origin, rotation, position, frame)
    sphere = (grid.centers @ frame[0].T + position - torch.tensor([4.0, 0.0, 1.5])).norm(dim=-1) < 1.2
    assert (maps["fusion_no_ground"][0] & sphere).sum() > 10
    alone = HitFusion(grid, 1).update(depth, camera, origin, rotation, position, frame)
    assert not (alone["fusion_no_ground"][0] & sphere).any()
    # the ground plane: voxels at or below the lowest hit (the ground, z = 0)
    grounded = maps["fusion"][0] & ~maps["fusion_no_ground"][0]
    world_z = grid.centers[:, 2] + position[0, 2]
    assert grounded.any() and (world_z[grounded] <= 1e-3).all()
    assert maps["fusion"][0][world_z <= -0.2].all()
    fusion.reset(torch.tensor([0]))
    blind = torch.full_like(depth, math.nan)
    maps = fusion.update(blind, camera, origin, rotation, position, frame)
    assert not maps["fusion"].any() and not maps["fusion_no_ground"].any()


def test_subset_update_matches_the_batch():
    camera, grid = Camera(CameraConfig(height=9, width=16)), Grid(GridConfig())
    scene = _scene(3)
    full, part = HitFusion(grid, 3), HitFusion(grid, 3)
    ids = torch.tensor([2, 0])
    for step in range(4):
        position = torch.tensor([[0.0, 0.0, 1.5], [0.5, 1.0, 2.0], [-1.0, -0.5, 1.0]]) + 0.3 * step
        yaw = torch.tensor([0.1, -0.3, 0.4]) * step
        depth, origin, rotation, frame = _view(camera, scene, position, yaw)
        expected = full.update(depth, camera, origin, rotation, position, frame)
        got = part.update(depth[ids], camera, origin[ids], rotation[ids], position[ids], frame[ids], ids)
        assert all(torch.equal(got[key], expected[key][ids]) for key in got)
    assert part.points[1].numel() == 0
