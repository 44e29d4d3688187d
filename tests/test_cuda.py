"""The CUDA path against the CPU: a seeded env rollout (physics, depth, grid maps, rewards) and a world-model loss
and gradient, run on the GPU and compared with the same computation on the CPU. Skipped without CUDA (their
``device`` is only ever a GPU here: the CPU run is the reference); ``pytest -m cuda`` selects them with the CUDA
variants of the device-independent tests."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from latents import deterministic_latents  # tests/ is on sys.path

from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.models.world_model import Spaces, WorldModel, WorldModelConfig
from mad.sim import tensors
from mad.sim.scene import SceneConfig


@pytest.fixture
def gpu(device) -> torch.device:
    if device.type == "cpu":
        pytest.skip("the CPU run is the reference these tests compare the GPU with")
    return device


def _rollout(cfg: NavigationConfig, actions: torch.Tensor) -> dict[str, torch.Tensor]:
    """A rollout of ``actions`` [steps, n, 3]; every episode (the first ones and those after resets) drawn on the
    CPU from ``cfg.seed``: random streams are per device, so a GPU env of the same seed would fly other scenes."""
    env = NavigationEnv(cfg)
    draws = NavigationEnv(dataclasses.replace(cfg, device="cpu"))
    env._sample_episodes = lambda n: tensors.to(draws._sample_episodes(n), env.device)
    obs = env.reset()
    out: dict[str, list[torch.Tensor]] = {"position": [], "reward": [], "depth": [], "occupancy": [], "visibility": []}
    for action in actions:
        obs, reward, _, _, _ = env.step(action.to(env.device))
        out["position"].append(env.state.position.cpu())
        out["reward"].append(reward.cpu())
        for key in ("depth", "occupancy", "visibility"):
            out[key].append(obs[key].cpu())
    return {key: torch.stack(values) for key, values in out.items()}


def test_a_seeded_rollout_on_the_gpu_agrees_with_the_cpu(gpu):
    scene = SceneConfig(kind="forest", sparsity=10.0)
    cfg = NavigationConfig(n_envs=8, grid_maps=True, seed=3, scene=scene, episode_time=0.5, sync_free=True)
    g = torch.Generator().manual_seed(0)
    actions = torch.tensor([0.0, 0.0, 9.81]) + 3.0 * (2 * torch.rand(40, 8, 3, generator=g) - 1)
    cpu = _rollout(cfg, actions)
    cuda = _rollout(dataclasses.replace(cfg, device=str(gpu)), actions)
    torch.testing.assert_close(cuda["position"], cpu["position"], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(cuda["reward"], cpu["reward"], atol=1e-3, rtol=1e-3)
    assert (cuda["depth"] - cpu["depth"]).abs().gt(1e-2).float().mean() < 1e-3  # (silhouette pixels may differ)
    for key in ("occupancy", "visibility"):  # voxels on a face may fall either way under other rounding
        assert (cuda[key] != cpu[key]).float().mean() < 1e-3, key


def test_the_sync_free_step_never_synchronises_the_gpu(gpu):
    """CUDA's own check of what HostSyncCounter asserts on the CPU (tests/envs/test_sync_free_step.py): with the
    sync debug mode at "error", any step that waits for the GPU raises."""
    from mad.envs.curriculum import CurriculumConfig

    cfg = NavigationConfig(
        n_envs=16,
        device=str(gpu),
        grid_maps=True,
        seed=2,
        episode_time=1.0,
        curriculum=CurriculumConfig(enabled=True, window=4),
    )
    env = NavigationEnv(cfg)
    assert env.sync_free
    env.reset()
    actions = torch.tensor([0.0, 0.0, 9.81], device=gpu) + 6.0 * (2 * torch.rand(60, 16, 3, device=gpu) - 1)
    torch.cuda.synchronize(gpu)
    torch.cuda.set_sync_debug_mode("error")
    try:
        for action in actions:
            env.step(action)
    finally:
        torch.cuda.set_sync_debug_mode("default")
    assert env.curriculum.difficulty >= 0.0


def test_the_world_model_loss_and_gradient_on_the_gpu_agree_with_the_cpu(gpu):
    spaces = Spaces(height=18, width=32, grid_shape=(4, 6, 5))
    torch.manual_seed(0)
    model = WorldModel(WorldModelConfig(deter=64, groups=4, classes=4, units=64, layers=1), spaces)
    g = torch.Generator().manual_seed(1)
    b, t = 3, 6
    batch = {
        "depth": 5.0 * torch.rand(b, t, 18, 32, generator=g),
        "proprioception": torch.randn(b, t, 9, generator=g),
        "action": 2 * torch.rand(b, t, 3, generator=g) - 1,
        "reward": torch.randn(b, t, generator=g),
        "continuation": torch.ones(b, t),
        "is_first": torch.zeros(b, t, dtype=torch.bool),
        "occupancy": torch.rand(b, t, spaces.n_voxels, generator=g) > 0.7,
        "visibility": torch.rand(b, t, spaces.n_voxels, generator=g) > 0.3,
    }
    batch["is_first"][:, 0] = True

    def loss_and_gradient(model: WorldModel, batch: dict, device: torch.device):
        model = model.to(device)
        model.zero_grad()
        with deterministic_latents():  # (no device RNG in the comparison)
            loss, _, _ = model.loss({k: v.to(device) for k, v in batch.items()})
        loss.backward()
        return loss.item(), torch.cat([p.grad.reshape(-1).cpu() for p in model.parameters() if p.grad is not None])

    cpu_loss, cpu_grad = loss_and_gradient(model, batch, torch.device("cpu"))
    gpu_loss, gpu_grad = loss_and_gradient(model, batch, gpu)
    assert gpu_loss == pytest.approx(cpu_loss, rel=1e-4)
    torch.testing.assert_close(gpu_grad, cpu_grad, rtol=1e-3, atol=1e-5 * float(cpu_grad.abs().max()))
