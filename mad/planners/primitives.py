"""A receding-horizon motion-primitive planner for the point-mass quadrotor, batched over envs.

Every control step (30 Hz) and for every env:

1. **Primitives.** Constant velocity commands: headings within ``yaw_span_deg`` of the direction to the goal (every
   ``yaw_step_deg``), climb angles ``pitch_deg`` around the goal's elevation, speeds ``speed_fractions`` of the
   episode's desired max speed, and a stop (zero velocity).
2. **Prediction.** Each command is tracked by the controller below through the nominal vehicle model (paper eq. 1
   with the mid-range drag and lag, RK4 at ``sample_dt``) for ``horizon`` seconds from the current state: the
   primitive is the trajectory the vehicle would fly, momentum and actuation lag included.
3. **Cost.** A primitive is infeasible from the first sample whose clearance (a :class:`ClearanceFn`: the true
   signed distance, moving obstacles placed where they will be at the sample's time, or a depth map), less half
   the spacing to its neighbouring samples (so that the segments between samples keep it too), is below
   ``drone_radius + safety_margin``, or that leaves the geofence (the arena box, ``min_height`` above the ground
   and ``ceiling_margin`` below its top). Feasible ones cost
   ``goal_weight`` x the closest approach to the goal (m) + ``clearance_weight`` x the time spent within
   ``comfort_margin`` of the hard limit, nearer samples weighing more (s) + ``smooth_weight`` x the change of
   command (m/s).
4. **Choice.** The cheapest feasible primitive; with none, the one whose first infeasible sample comes latest
   (status ``BLOCKED``). A goal inside an obstacle or outside the geofence is refused (status ``UNREACHABLE``):
   the vehicle stops and holds.
5. **Control.** ``u = g e_z + tracking_gain (v_cmd - v) + drag v_cmd`` (world frame: the velocity error plus the
   nominal drag at the commanded speed), rotated into the local frame: the agents' action.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from mad.config import check_range
from mad.sim import dynamics
from mad.sim.dynamics import DynamicsConfig, DynamicsParams, QuadState
from mad.sim.frames import DEG, world_to_local, yaw_rotation

# (primitive samples [n, C, S, 3] world frame, their lookahead times [S] in s) -> clearance (m) [n, C, S]
ClearanceFn = Callable[[Tensor, Tensor], Tensor]

PLANNING, BLOCKED, UNREACHABLE = 0, 1, 2  # planner status per env
STATUS_NAMES = ("planning", "blocked", "unreachable")


@dataclass
class PlannerConfig:
    horizon: float = 2.0  # s: duration of each primitive
    sample_dt: float = 0.1  # s: spacing of the predicted samples checked for collision
    yaw_span_deg: float = 75.0  # primitives' headings within +- this of the goal direction
    yaw_step_deg: float = 10.0
    pitch_deg: tuple[float, ...] = (-15.0, 0.0, 15.0)  # climb angles around the goal's elevation
    speed_fractions: tuple[float, ...] = (1.0, 0.6, 0.3)  # of the episode's desired max speed (plus a stop)
    safety_margin: float = 0.15  # m of clearance beyond the drone radius that a primitive must keep
    comfort_margin: float = 0.6  # m beyond the hard limit where the clearance cost starts
    goal_weight: float = 1.0
    clearance_weight: float = 2.0
    smooth_weight: float = 0.2
    tracking_gain: float = 2.0  # 1/s
    min_height: float = 0.4  # m above the ground
    ceiling_margin: float = 0.4  # m below the arena top
    voxel: float = 0.2  # m: the depth planner's map resolution
    sensing_speed_limit: bool = True  # depth planner: no faster than it can stop within the camera's range

    def __post_init__(self) -> None:
        check_range("planner.horizon", self.horizon, 0.1, 20.0)
        check_range("planner.sample_dt", self.sample_dt, 0.005, self.horizon)
        check_range("planner.yaw_span_deg", self.yaw_span_deg, 0.0, 180.0)
        check_range("planner.yaw_step_deg", self.yaw_step_deg, 0.5, 180.0)
        for i, pitch in enumerate(self.pitch_deg):
            check_range(f"planner.pitch_deg[{i}]", pitch, -80.0, 80.0)
        for i, fraction in enumerate(self.speed_fractions):
            check_range(f"planner.speed_fractions[{i}]", fraction, 0.01, 2.0)
        for name in ("safety_margin", "comfort_margin", "goal_weight", "clearance_weight", "smooth_weight",
                     "min_height", "ceiling_margin"):  # fmt: skip
            check_range(f"planner.{name}", getattr(self, name), 0.0, 100.0)
        check_range("planner.tracking_gain", self.tracking_gain, 0.1, 20.0)
        check_range("planner.voxel", self.voxel, 0.02, 2.0)

    @property
    def n_samples(self) -> int:
        return max(1, round(self.horizon / self.sample_dt))


class PrimitivePlanner:
    """Plans for ``n`` envs at once; :meth:`act` maps the current state to the local-frame action [n, 3]."""

    def __init__(
        self, cfg: PlannerConfig, dynamics_cfg: DynamicsConfig, drone_radius: float, n_envs: int, device
    ) -> None:
        self.cfg, self.dynamics_cfg = cfg, dynamics_cfg
        self.hard = drone_radius + cfg.safety_margin
        self.device = torch.device(device)
        yaws = torch.arange(-cfg.yaw_span_deg, cfg.yaw_span_deg + 1e-6, cfg.yaw_step_deg, device=self.device)
        grid = torch.cartesian_prod(
            yaws * DEG,
            torch.tensor(cfg.pitch_deg, device=self.device) * DEG,
            torch.tensor(cfg.speed_fractions, device=self.device),
        )
        stop = torch.zeros(1, 3, device=self.device)
        self.primitives = torch.cat([grid, stop])  # [C, 3]: yaw offset, pitch offset, speed fraction (stop: 0)
        self.predict_cfg = DynamicsConfig(
            dt=cfg.sample_dt, gravity=dynamics_cfg.gravity, heading_gain=dynamics_cfg.heading_gain
        )
        self.drag = sum(dynamics_cfg.drag_range) / 2
        self.lag = sum(dynamics_cfg.lag_range) / 2
        self.previous = torch.zeros(n_envs, 3, device=self.device)  # last velocity command
        self.status = torch.zeros(n_envs, dtype=torch.long, device=self.device)  # PLANNING / BLOCKED / UNREACHABLE

    @property
    def n_primitives(self) -> int:
        return self.primitives.shape[0]

    def reset(self, ids: Tensor, velocity: Tensor) -> None:
        """Start new episodes in envs ``ids`` (the previous command becomes the current velocity [k, 3])."""
        self.previous[ids] = velocity
        self.status[ids] = PLANNING

    def commands(self, position: Tensor, target: Tensor, max_speed: Tensor) -> Tensor:
        """World-frame velocity commands of every primitive [n, C, 3]."""
        offset = target - position
        goal_yaw = torch.atan2(offset[:, 1], offset[:, 0])
        goal_pitch = torch.atan2(offset[:, 2], offset[:, :2].norm(dim=-1)).clamp(-30 * DEG, 30 * DEG)
        yaw = goal_yaw[:, None] + self.primitives[:, 0]
        pitch = goal_pitch[:, None] + self.primitives[:, 1]
        speed = max_speed[:, None] * self.primitives[:, 2]
        direction = torch.stack(
            [torch.cos(pitch) * torch.cos(yaw), torch.cos(pitch) * torch.sin(yaw), torch.sin(pitch)], -1
        )
        return speed[..., None] * direction

    def control(self, velocity_command: Tensor, velocity: Tensor) -> Tensor:
        """World-frame thrust-acceleration command tracking ``velocity_command`` (module docstring, step 5)."""
        up = torch.zeros_like(velocity)
        up[..., 2] = self.dynamics_cfg.gravity
        return up + self.cfg.tracking_gain * (velocity_command - velocity) + self.drag * velocity_command

    def predict(self, state: QuadState, commands: Tensor, params: DynamicsParams) -> Tensor:
        """Sample positions [n, C, S, 3] of every primitive tracked from ``state`` through the nominal model."""
        n, c = commands.shape[:2]
        rows = QuadState(
            *(x.repeat_interleave(c, 0) for x in (state.position, state.velocity, state.thrust, state.heading))
        )
        flat_commands = commands.reshape(n * c, 3)
        nominal = DynamicsParams(
            torch.full((n * c,), self.drag, device=self.device),
            torch.full((n * c,), self.lag, device=self.device),
            params.acc_low.repeat_interleave(c, 0),
            params.acc_high.repeat_interleave(c, 0),
        )
        samples = []
        for _ in range(self.cfg.n_samples):
            frame = yaw_rotation(rows.heading)
            local = world_to_local(self.control(flat_commands, rows.velocity), frame)
            world = torch.einsum("nij,nj->ni", frame, dynamics.clip_command(local, nominal))
            rows = dynamics.step(rows, world, nominal, self.predict_cfg)
            samples.append(rows.position)
        return torch.stack(samples, 1).reshape(n, c, -1, 3)

    @torch.no_grad()
    def act(
        self,
        state: QuadState,
        params: DynamicsParams,
        target: Tensor,
        max_speed: Tensor,
        clearance: ClearanceFn,
        geofence: tuple[Tensor, Tensor, Tensor],
        unreachable: Tensor,
    ) -> Tensor:
        """The local-frame action [n, 3] of the chosen primitive. ``geofence``: (arena low [n, 3], high [n, 3],
        ground height [n]); ``unreachable`` [n]: goals to refuse (the vehicle stops)."""
        cfg, n = self.cfg, state.position.shape[0]
        commands = self.commands(state.position, target, max_speed)  # [n, C, 3]
        samples = self.predict(state, commands, params)  # [n, C, S, 3]
        s = samples.shape[2]
        # Clearance beyond the hard limit, less half the distance to the next sample: the clearance is 1-Lipschitz,
        # so a sample with room >= 0 keeps the hard limit over its half of the segments on either side.
        gap = (samples[:, :, 1:] - samples[:, :, :-1]).norm(dim=-1)
        half_gap = 0.5 * torch.maximum(F.pad(gap, (1, 0)), F.pad(gap, (0, 1)))  # [n, C, S]
        lookahead = cfg.sample_dt * torch.arange(1, s + 1, device=self.device)
        room = clearance(samples, lookahead) - self.hard - half_gap
        low, high, ground = geofence
        inside = ((samples[..., :2] >= low[:, None, None, :2]) & (samples[..., :2] <= high[:, None, None, :2])).all(-1)
        inside &= samples[..., 2] >= (ground + cfg.min_height)[:, None, None]
        inside &= samples[..., 2] <= (high[:, 2] - cfg.ceiling_margin)[:, None, None]
        bad = (room < 0) | ~inside
        first_bad = torch.where(bad.any(-1), bad.float().argmax(-1), s)  # [n, C]: samples before the first violation
        feasible = first_bad == s
        depth = torch.linspace(1.0, 0.5, s, device=self.device)  # near samples weigh more
        closeness = (1 - room / max(cfg.comfort_margin, 1e-6)).clamp(0, 1)
        cost = cfg.goal_weight * (samples - target[:, None, None]).norm(dim=-1).amin(-1)
        cost += cfg.clearance_weight * cfg.sample_dt * (closeness * depth).sum(-1)
        cost += cfg.smooth_weight * (commands - self.previous[:, None]).norm(dim=-1)
        ranked = torch.where(feasible, cost, math.inf)
        best = ranked.argmin(-1)
        fallback = (first_bad.float() - 1e-3 * cost).argmax(-1)  # latest violation, then cheapest
        any_feasible = feasible.any(-1)
        choice = torch.where(any_feasible, best, fallback)
        choice = torch.where(unreachable, self.n_primitives - 1, choice)  # the stop primitive
        self.status = torch.where(unreachable, UNREACHABLE, torch.where(any_feasible, PLANNING, BLOCKED))
        command = commands[torch.arange(n, device=self.device), choice]  # [n, 3]
        self.previous = command
        world = self.control(command, state.velocity)
        return world_to_local(world, yaw_rotation(state.heading))
