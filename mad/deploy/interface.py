"""The flight-controller side of a deployed policy, written with the simulator's own functions so that the exported
graphs compute exactly what training saw.

Frames (as in :mod:`mad.sim.frames`): world ENU-like with z up; body x forward, z along the thrust; quaternions
``(w, x, y, z)`` rotate body vectors into the world. The *local* frame is the world rotated about z by the heading,
the horizontal direction of body x.

- :func:`odometry_observation`: odometry (world-frame position, velocity, attitude) plus target and desired max
  speed -> the 9-d local-frame sensory vector ``[v_tar, v, body z]`` the policy reads.
- :func:`attitude_setpoint`: the policy's local-frame thrust-acceleration command plus the current velocity and
  attitude -> an attitude quaternion (body z along the commanded thrust, heading turned toward the velocity as the
  simulator turns it) and a collective thrust normalised so that ``hover_thrust`` holds 1 g.
"""

from __future__ import annotations

from torch import Tensor, nn

from mad.envs.navigation import local_observation
from mad.sim.dynamics import turn_heading
from mad.sim.frames import body_rotation, local_to_world, matrix_to_quaternion, quaternion_to_matrix, yaw_rotation
from mad.sim.geometry import safe_norm


def heading_of(attitude: Tensor) -> Tensor:
    """Unit horizontal heading [n, 2] of attitude quaternions [n, 4]: the horizontal direction of body x (defined
    while the thrust points upward, as it always does in flight)."""
    body_x = quaternion_to_matrix(attitude)[:, :2, 0]
    return body_x / safe_norm(body_x, keepdim=True)


def odometry_observation(
    position: Tensor, velocity: Tensor, attitude: Tensor, target: Tensor, max_speed: Tensor
) -> Tensor:
    """The policy's 9-d sensory vector [n, 9] from world-frame ``position``, ``velocity``, ``target`` [n, 3], the
    ``attitude`` quaternion [n, 4] and the desired max speed [n] (m/s)."""
    up = quaternion_to_matrix(attitude)[:, :, 2]
    return local_observation(position, velocity, up, heading_of(attitude), target, max_speed)


def attitude_setpoint(
    command: Tensor, velocity: Tensor, attitude: Tensor, hover_thrust: Tensor, gravity: float, heading_gain: float
) -> tuple[Tensor, Tensor]:
    """(attitude quaternion [n, 4], normalised collective thrust [n] in [0, 1]) realising the local-frame thrust
    acceleration ``command`` [n, 3] (m/s^2) flown from ``attitude`` at ``velocity``; ``hover_thrust`` [n] is the
    normalised thrust that holds ``gravity``."""
    heading = heading_of(attitude)
    world_command = local_to_world(command, yaw_rotation(heading))
    quaternion = matrix_to_quaternion(body_rotation(world_command, turn_heading(heading, velocity, heading_gain)))
    thrust = (hover_thrust * safe_norm(world_command) / gravity).clamp(0.0, 1.0)
    return quaternion, thrust


class Observation(nn.Module):
    """:func:`odometry_observation` as a module (exported as ``observation.onnx``)."""

    def forward(self, position: Tensor, velocity: Tensor, attitude: Tensor, target: Tensor, max_speed: Tensor):
        return odometry_observation(position, velocity, attitude, target, max_speed)


class Setpoint(nn.Module):
    """:func:`attitude_setpoint` as a module (exported as ``setpoint.onnx``), gravity and heading gain fixed."""

    def __init__(self, gravity: float, heading_gain: float):
        super().__init__()
        self.gravity, self.heading_gain = gravity, heading_gain

    def forward(self, command: Tensor, velocity: Tensor, attitude: Tensor, hover_thrust: Tensor):
        return attitude_setpoint(command, velocity, attitude, hover_thrust, self.gravity, self.heading_gain)


def quaternion_of(thrust: Tensor, heading: Tensor) -> Tensor:
    """The attitude quaternion [n, 4] of a simulator state (body z along the thrust ``[n, 3]``, body x in the
    vertical plane of ``heading`` [n, 2]): what a VIO would report for it."""
    return matrix_to_quaternion(body_rotation(thrust, heading))
