"""Continuous point-mass quadrotor dynamics (MAD paper eq. 1), integrated with RK4.

    p' = v
    v' = a + g - d v
    a' = lambda (u - a)

``a`` is the thrust acceleration (world frame), ``u`` the commanded thrust acceleration held constant over a step
(zero-order hold), ``d`` the mass-normalised linear drag and ``lambda`` the actuation / attitude-tracking lag. All
operations are differentiable so that gradients flow from future states back to the commands (SHAC).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from mad.config import check_interval, check_range


@dataclass
class DynamicsConfig:
    dt: float = 1.0 / 30.0  # control period (s)
    substeps: int = 1  # RK4 steps per control period
    gravity: float = 9.81  # m/s^2
    drag_range: tuple[float, float] = (0.3, 0.45)  # per-env uniform range of d (1/s)
    lag_range: tuple[float, float] = (2.5, 2.7)  # per-env uniform range of lambda (1/s)
    max_acc_xy: float = 20.0  # |u_x|, |u_y| limit in the local frame (m/s^2)
    max_acc_z: float = 40.0  # u_z in [0, max_acc_z] (m/s^2): thrust never points down
    heading_gain: float = 0.1  # heading <- normalise(heading + gain * v_xy): turns toward the velocity (s/m)

    def __post_init__(self) -> None:
        check_range("dynamics.dt", self.dt, 1e-4, 1.0)
        check_range("dynamics.substeps", self.substeps, 1, 100)
        check_range("dynamics.gravity", self.gravity, 0.0, 100.0)
        check_interval("dynamics.drag_range", self.drag_range, 0.0, 10.0)
        check_interval("dynamics.lag_range", self.lag_range, 0.01, 1000.0)
        check_range("dynamics.max_acc_xy", self.max_acc_xy, 0.0, 1000.0)
        check_range("dynamics.max_acc_z", self.max_acc_z, self.gravity, 1000.0)
        check_range("dynamics.heading_gain", self.heading_gain, 0.0, 100.0)


def action_box(cfg: DynamicsConfig) -> tuple[list[float], list[float]]:
    """(low, high) of the local-frame thrust-acceleration command (m/s^2): horizontal +- max_acc_xy, vertical in
    [0, max_acc_z] (thrust never points down)."""
    return [-cfg.max_acc_xy, -cfg.max_acc_xy, 0.0], [cfg.max_acc_xy, cfg.max_acc_xy, cfg.max_acc_z]


@dataclass
class DynamicsParams:
    """Per-env physical parameters (domain randomisation)."""

    drag: Tensor  # [n]
    lag: Tensor  # [n]
    acc_low: Tensor  # [n, 3] local-frame command lower bound
    acc_high: Tensor  # [n, 3]

    @staticmethod
    def sample(cfg: DynamicsConfig, n: int, generator: torch.Generator, device: torch.device) -> DynamicsParams:
        def uniform(bounds: tuple[float, float]) -> Tensor:
            return bounds[0] + (bounds[1] - bounds[0]) * torch.rand(n, generator=generator, device=device)

        low, high = (torch.tensor(bound, device=device).expand(n, 3).clone() for bound in action_box(cfg))
        return DynamicsParams(uniform(cfg.drag_range), uniform(cfg.lag_range), low, high)


@dataclass
class QuadState:
    """Translational state of every env (world frame) plus the heading that defines the local frame."""

    position: Tensor  # [n, 3]
    velocity: Tensor  # [n, 3]
    thrust: Tensor  # [n, 3] thrust acceleration a
    heading: Tensor  # [n, 2] unit horizontal vector: the local frame's x axis

    def detach(self) -> QuadState:
        return QuadState(self.position.detach(), self.velocity.detach(), self.thrust.detach(), self.heading.detach())

    def take(self, env_ids: Tensor) -> QuadState:
        return QuadState(self.position[env_ids], self.velocity[env_ids], self.thrust[env_ids], self.heading[env_ids])

    def where(self, condition: Tensor, other: QuadState) -> QuadState:
        """``other`` where ``condition`` [n] holds, ``self`` elsewhere (keeps gradients of the kept entries)."""
        c = condition[:, None]
        return QuadState(
            torch.where(c, other.position, self.position),
            torch.where(c, other.velocity, self.velocity),
            torch.where(c, other.thrust, self.thrust),
            torch.where(c, other.heading, self.heading),
        )


def derivatives(velocity: Tensor, thrust: Tensor, command: Tensor, params: DynamicsParams, gravity: Tensor):
    """Right-hand side of eq. (1): (p', v', a')."""
    return (
        velocity,
        thrust + gravity - params.drag[:, None] * velocity,
        params.lag[:, None] * (command - thrust),
    )


def step(state: QuadState, command: Tensor, params: DynamicsParams, cfg: DynamicsConfig) -> QuadState:
    """Advance by one control period ``cfg.dt`` with the world-frame command ``command`` [n, 3] held constant."""
    gravity = torch.tensor([0.0, 0.0, -cfg.gravity], device=command.device, dtype=command.dtype)
    h = cfg.dt / cfg.substeps
    p, v, a = state.position, state.velocity, state.thrust
    for _ in range(cfg.substeps):
        k1 = derivatives(v, a, command, params, gravity)
        k2 = derivatives(v + 0.5 * h * k1[1], a + 0.5 * h * k1[2], command, params, gravity)
        k3 = derivatives(v + 0.5 * h * k2[1], a + 0.5 * h * k2[2], command, params, gravity)
        k4 = derivatives(v + h * k3[1], a + h * k3[2], command, params, gravity)
        p = p + h / 6.0 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        v = v + h / 6.0 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        a = a + h / 6.0 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
    return QuadState(p, v, a, turn_heading(state.heading, v, cfg.heading_gain))


def turn_heading(heading: Tensor, velocity: Tensor, gain: float) -> Tensor:
    """The heading [n, 2] turned toward the horizontal velocity [n, 3]: ``normalise(heading + gain * v_xy)``,
    kept where the sum cancels out (the local frame's yaw follows the flight direction)."""
    turned = heading + gain * velocity[:, :2]
    length = torch.sqrt((turned * turned).sum(-1, keepdim=True) + 1e-12)
    return torch.where(length > 1e-3, turned / length, heading)


def clip_command(action_local: Tensor, params: DynamicsParams) -> Tensor:
    """Clamp a local-frame thrust-acceleration command to the per-env limits."""
    return torch.maximum(torch.minimum(action_local, params.acc_high), params.acc_low)
