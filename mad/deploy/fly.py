"""Flying an exported policy in the simulator through :class:`~mad.deploy.runtime.DeployedPolicy` (``mad fly``):
the env's depth image and the odometry a VIO would report (position, velocity, attitude of the simulated state)
go in, the runtime's command comes out; no PyTorch model is in the loop."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import torch
from torch import Tensor

from mad.config import from_dict, to_dict
from mad.deploy.export import grid_definition
from mad.deploy.runtime import DeployedPolicy, Odometry, read_manifest
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.envs.policies import Policy
from mad.sim.frames import body_rotation, matrix_to_quaternion


def exported_env_config(directory: str | Path) -> NavigationConfig:
    """The training env config stored in an export's manifest."""
    return from_dict(NavigationConfig, read_manifest(directory)["env"])


def odometry_of(env: NavigationEnv) -> Odometry:
    """What a VIO would report for the env's current states (numpy, world frame)."""
    state = env.state
    attitude = matrix_to_quaternion(body_rotation(state.thrust, state.heading))  # body z along the thrust
    return Odometry(state.position.cpu().numpy(), state.velocity.cpu().numpy(), attitude.cpu().numpy())


def deployed_policy(
    directory: str | Path, threads: int = 1, precision: str = "float32", latent: str = "mode", seed: int = 0
) -> Callable[[NavigationEnv], Policy]:
    """A policy factory ``env -> policy`` flying the export in ``directory`` (checked against the env's camera and
    grid) for all of the env's vehicles at once, on the latent mode or on samples seeded by ``seed``."""

    def factory(env: NavigationEnv) -> Policy:
        camera, grid = to_dict(env.cfg.camera), grid_definition(env.cfg.grid)
        runtime = DeployedPolicy(
            directory, threads, batch=env.n_envs, camera=camera, grid=grid, precision=precision, latent=latent,
            seed=seed,
        )  # fmt: skip

        def policy(obs: dict[str, Tensor]) -> Tensor:
            runtime.reset(starting=obs["is_first"].cpu().numpy())
            target, speed = env.scene.target.cpu().numpy(), env.max_speed.cpu().numpy()
            setpoint = runtime.act(obs["depth"].cpu().numpy(), odometry_of(env), target, speed)
            return torch.from_numpy(setpoint.acceleration).to(env.device)

        return policy

    return factory
