"""The lifted depth encoder: its frames land where the camera saw them, on both kernels."""

from __future__ import annotations

import dataclasses

import torch

from mad.algos.world_model_trainer import env_spaces
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.models.world_model import lifted_encoder
from mad.sim.camera import CameraConfig
from mad.sim.frames import body_rotation, world_to_local, yaw_rotation


def _flown_env(seed: int, scene: str = "cluttered", pitch: float = 0.0) -> tuple[NavigationEnv, dict]:
    """An env with a jitter-free camera (so the nominal mount is the true one) after a few random steps."""
    camera = CameraConfig(jitter_deg=(0.0, 0.0, 0.0), mount_pitch_deg=pitch)
    cfg = NavigationConfig(n_envs=6, seed=seed, grid_maps=True, camera=camera)
    cfg = dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, kind=scene))
    env = NavigationEnv(cfg)
    obs = env.reset()
    generator = torch.Generator().manual_seed(seed)
    for _ in range(12):
        obs = env.step(2 * torch.rand(6, 3, generator=generator) - 1)[0]
    return env, obs


def _expected_hits(env: NavigationEnv, depth: torch.Tensor) -> torch.Tensor:
    """Hit counts [n, X, Y, Z] from the env's true camera pose in the world: every return's point, taken to the
    local frame of the drone and binned into the grid's voxels."""
    state, camera, grid = env.state, env.camera, env.grid
    origin, rotation = camera.pose(state.position, body_rotation(state.thrust, state.heading), env.mount)
    d = depth.reshape(depth.shape[0], -1).double()
    points = origin.double()[:, None] + d[..., None] * torch.einsum("nij,pj->npi", rotation.double(),
                                                                     camera.pixel_directions.double())  # fmt: skip
    local = world_to_local(points - state.position.double()[:, None], yaw_rotation(state.heading).double())
    cell = torch.floor((local - torch.tensor(grid.low, dtype=torch.float64)) / grid.voxel_size).long()
    size = torch.tensor(grid.shape)
    keep = ((cell >= 0) & (cell < size).all(-1, keepdim=True)).all(-1) & (d < camera.cfg.max_range)
    counts = torch.zeros(depth.shape[0], *grid.shape)
    for env_id, (i, j, k) in zip(keep.nonzero()[:, 0].tolist(), cell[keep].tolist(), strict=True):
        counts[env_id, i, j, k] += 1
    return counts


def test_hits_land_in_the_voxels_of_the_true_points():
    for seed, scene, pitch in ((0, "cluttered", 0.0), (1, "forest", 0.0), (2, "cluttered", 15.0)):
        env, obs = _flown_env(seed, scene, pitch)
        encoder = lifted_encoder(env_spaces(env.cfg), 4, 2, 8)
        image = encoder.lift(obs["depth"], obs["proprioception"][:, 6:9])  # [n, 5 Z, X, Y]
        z = env.grid.shape[2]
        hits = torch.expm1(image[:, :z]).permute(0, 2, 3, 1)  # [n, X, Y, Z]
        expected = _expected_hits(env, obs["depth"])
        assert expected.sum() > 100
        # points within float rounding of a voxel face may land on either side: a handful at most
        assert (hits.round() - expected).abs().sum() <= 2e-3 * expected.sum()
        offsets = image[:, 2 * z :].reshape(obs["depth"].shape[0], 3, z, *env.grid.shape[:2])
        assert offsets.abs().max() <= 0.5 + 1e-4  # mean offsets stay inside their voxel
        free = image[:, z : 2 * z]
        assert free.sum() > 0 and torch.all(
            (free > 0) <= obs["visibility"].view(-1, *env.grid.shape).permute(0, 3, 1, 2)
        )


def test_cpu_kernel_equals_the_torch_reference():
    env, obs = _flown_env(3)
    encoder = lifted_encoder(env_spaces(env.cfg), 4, 2, 8)
    depth, up = obs["depth"], obs["proprioception"][:, 6:9]
    n = depth.shape[0]
    body = body_rotation(up, torch.tensor([1.0, 0.0]).expand(n, 2))
    sums = encoder.lift_sums(depth.reshape(n, -1), body @ encoder.mount_rotation, body @ encoder.mount_offset)
    mean_offset = sums[:, 2:] / sums[:, :1].clamp_min(1.0)
    reference = torch.cat([torch.log1p(sums[:, :2]), mean_offset], 1).permute(0, 1, 4, 2, 3).flatten(1, 2)
    assert torch.allclose(encoder.lift(depth, up), reference, atol=1e-4)
