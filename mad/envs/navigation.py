"""Vision-based navigation to a target (MAD paper section III-A): observation, reward eq. (3)-(6), resets.

Batched and torch-native: ``reset() -> obs`` and ``step(action) -> (obs, reward, terminated, truncated, info)`` on
``[n_envs, ...]`` tensors, with automatic per-env reset (the pre-reset observation is in
``info["final_observation"]``). Actions are desired thrust accelerations (m/s^2) in the local frame, clipped to
``env.action_low`` / ``env.action_high``.

Episode ends: collision (the drone sphere of ``drone_radius`` touches an obstacle or the ground) *terminates*;
reaching the target (within ``success_radius``, without collision), the time limit, or leaving the arena
*truncate* (a learner should bootstrap there). Time alignment: the observation returned by ``step`` is rendered
from the state *after* the step, and the reward scores that same transition.
"""

from __future__ import annotations

import time
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor

from mad.config import ConfigError, check_interval, check_range
from mad.sim import dynamics
from mad.sim.camera import Camera, CameraConfig
from mad.sim.dynamics import DynamicsConfig, DynamicsParams, QuadState
from mad.sim.frames import body_rotation, local_to_world, world_to_local, yaw_rotation
from mad.sim.geometry import safe_norm
from mad.sim.scene import Scene, SceneConfig, generate_scene

PROPRIOCEPTION_DIM = 9
REWARD_TERMS = ("survival", "collision", "velocity", "position", "height", "approach", "avoid", "jerk")


@dataclass
class RewardConfig:
    """Weights of paper eq. (3); the survival term is the constant r_srvl = ``survival`` per step."""

    survival: float = 0.3
    collision: float = 5.0
    velocity: float = 0.06
    position: float = 0.5
    height: float = 0.2
    approach: float = 0.6
    avoid: float = 0.3
    jerk: float = 0.005

    def __post_init__(self) -> None:
        for name in REWARD_TERMS:
            check_range(f"reward.{name}", getattr(self, name), 0.0, 1e3)


@dataclass
class NavigationConfig:
    n_envs: int = 256
    device: str = "cpu"
    seed: int = 0
    scene: SceneConfig = field(default_factory=SceneConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    render_depth: bool = True  # camera on; off leaves "depth" out of the observation
    max_speed: tuple[float, float] = (3.0, 6.0)  # per-episode desired max speed v_max of eq. (2) (m/s)
    episode_time: float = 20.0  # time limit (s)
    success_radius: float = 0.5  # reaching within this distance of the target is a success (m)
    drone_radius: float = 0.2  # collision sphere (m)
    privileged_obstacles: int = 8  # nearest obstacles described in the privileged critic state
    differentiable: bool = False  # keep the autograd graph through steps (SHAC); call env.detach() to cut it

    def __post_init__(self) -> None:
        check_range("env.n_envs", self.n_envs, 1, 1 << 22)
        check_interval("env.max_speed", self.max_speed, 0.1, 50.0)
        check_range("env.episode_time", self.episode_time, self.dynamics.dt, 3600.0)
        check_range("env.success_radius", self.success_radius, 0.01, 10.0)
        check_range("env.drone_radius", self.drone_radius, 0.0, 2.0)
        check_range("env.privileged_obstacles", self.privileged_obstacles, 0, 256)
        if not (self.device == "cpu" or self.device.startswith("cuda")):
            raise ConfigError(f"env.device={self.device!r} is not allowed; use cpu or cuda[:index]")


def target_velocity(position: Tensor, target: Tensor, max_speed: Tensor) -> Tensor:
    """Paper eq. (2): the offset to the target, scaled down to at most ``max_speed`` [n] in norm."""
    offset = target - position
    return offset / torch.clamp(safe_norm(offset, keepdim=True) / max_speed[:, None], min=1.0)


def proprioception(state: QuadState, target: Tensor, max_speed: Tensor) -> Tensor:
    """The 9-d sensory vector [v_tar, v, body z] in the local frame: [n, 9]."""
    frame = yaw_rotation(state.heading)
    up = body_rotation(state.thrust, state.heading)[:, :, 2]
    world = torch.stack([target_velocity(state.position, target, max_speed), state.velocity, up], 1)  # [n, 3, 3]
    return world_to_local(world, frame).reshape(-1, PROPRIOCEPTION_DIM)


def navigation_reward(
    state: QuadState,
    previous_thrust: Tensor,
    command: Tensor,
    collided: Tensor,
    scene: Scene,
    max_speed: Tensor,
    weights: RewardConfig,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Paper eq. (3)-(6) for the transition that ended in ``state``; returns (total [n], unweighted terms)."""
    p, v = state.position, state.velocity
    target = scene.target
    terms = {
        "survival": torch.full_like(p[:, 0], weights.survival),
        "collision": -collided.to(p.dtype),
        "velocity": -F.smooth_l1_loss(
            safe_norm(target_velocity(p, target, max_speed) - v), torch.zeros_like(p[:, 0]), reduction="none"
        ),
        "position": torch.exp(-safe_norm(p - target)),
        "height": torch.exp(-(p[:, 2] - target[:, 2]).abs()),
        "jerk": -((command - previous_thrust) ** 2).sum(-1),
    }
    terms["approach"], terms["avoid"] = approach_avoid(p, v, scene)
    total = terms["survival"] + sum(getattr(weights, name) * terms[name] for name in REWARD_TERMS[1:])
    return total, terms


def approach_avoid(position: Tensor, velocity: Tensor, scene: Scene) -> tuple[Tensor, Tensor]:
    """r_app and r_avoid of eq. (5)-(6), taken from the obstacle with the lowest r_app (the most dangerous)."""
    mask = scene.obstacle_mask
    if mask.shape[1] == 0:
        zero = torch.zeros_like(position[:, 0])
        return zero, zero
    relative = scene.obstacle_nearest(position[:, None])[:, 0] - position[:, None]  # [n, K, 3]
    distance = safe_norm(relative)
    unit = relative / distance[..., None]
    speed_along = (velocity[:, None] * unit).sum(-1)  # v . p_rel / |p_rel|
    v_app = speed_along[..., None] * unit
    v_avoid = velocity[:, None] - v_app
    approaching = (speed_along > 0) & mask
    closeness = torch.exp(-distance)
    r_app = torch.where(approaching, -safe_norm(v_app) * closeness, 0.0)
    r_avoid = torch.where(approaching, safe_norm(v_avoid) * closeness, 0.0)
    k = r_app.argmin(-1, keepdim=True)
    return r_app.gather(1, k)[:, 0], r_avoid.gather(1, k)[:, 0]


class NavigationEnv:
    """Batched navigation task over :mod:`mad.sim` (see the module docstring for the API)."""

    def __init__(self, cfg: NavigationConfig) -> None:
        self.cfg = cfg
        self.device = torch.device(cfg.device)
        self.n_envs = cfg.n_envs
        self.dt = cfg.dynamics.dt
        self.max_episode_steps = max(1, round(cfg.episode_time / self.dt))
        self.generator = torch.Generator(device=self.device).manual_seed(cfg.seed)
        self.camera = Camera(cfg.camera, self.device) if cfg.render_depth else None
        self.profile: dict[str, float] | None = None  # set to {} to accumulate seconds per phase
        n = self.n_envs
        self.scene: Scene = generate_scene(cfg.scene, n, self.generator, self.device)
        self.params = DynamicsParams.sample(cfg.dynamics, n, self.generator, self.device)
        self.mount = self._sample_mount(n)
        self.max_speed = torch.zeros(n, device=self.device)
        zeros = torch.zeros(n, 3, device=self.device)
        self.state = QuadState(zeros, zeros, zeros, torch.zeros(n, 2, device=self.device))
        self.episode_step = torch.zeros(n, dtype=torch.long, device=self.device)
        self.episode_return = torch.zeros(n, device=self.device)
        self.path_length = torch.zeros(n, device=self.device)
        self.peak_speed = torch.zeros(n, device=self.device)
        self.speed_sum = torch.zeros(n, device=self.device)
        self.obs: dict[str, Tensor] | None = None

    # ----------------------------------------------------------------------------------------- spaces
    @property
    def action_low(self) -> Tensor:
        return self.params.acc_low

    @property
    def action_high(self) -> Tensor:
        return self.params.acc_high

    @property
    def action_dim(self) -> int:
        return 3

    @property
    def privileged_dim(self) -> int:
        return 14 + 4 * self.cfg.privileged_obstacles

    @property
    def observation_shapes(self) -> dict[str, tuple[int, ...]]:
        shapes = {"proprioception": (PROPRIOCEPTION_DIM,), "privileged": (self.privileged_dim,)}
        if self.camera is not None:
            shapes["depth"] = (self.cfg.camera.height, self.cfg.camera.width)
        return shapes

    # ------------------------------------------------------------------------------------------- API
    def reset(self) -> dict[str, Tensor]:
        """Reset every env (new scenes) and return the first observation."""
        with self._grad_context():
            self._reset_envs(torch.arange(self.n_envs, device=self.device))
            self.obs = self._observe(self.state, self.scene, self.mount, self.max_speed)
        return self.obs

    def step(self, action: Tensor):
        """Apply local-frame thrust-acceleration commands ``action`` [n_envs, 3] for one control period."""
        if self.obs is None:
            raise RuntimeError("call env.reset() before env.step()")
        self._check_action(action)
        with self._grad_context():
            return self._step(action)

    def detach(self) -> None:
        """Cut the autograd graph at the current state (differentiable mode)."""
        self.state = self.state.detach()
        self.obs = {key: value.detach() for key, value in self.obs.items()}

    def privileged_state(self) -> Tensor:
        """Full state for asymmetric critics: [n, privileged_dim] (see :meth:`_privileged`)."""
        return self.obs["privileged"]

    # ------------------------------------------------------------------------------------ internals
    def _grad_context(self):
        return nullcontext() if self.cfg.differentiable else torch.no_grad()

    @contextmanager
    def _phase(self, name: str):
        if self.profile is None:
            yield
            return
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        start = time.perf_counter()
        yield
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self.profile[name] = self.profile.get(name, 0.0) + time.perf_counter() - start

    def _check_action(self, action: Tensor) -> None:
        if not isinstance(action, Tensor):
            raise TypeError(f"action must be a torch.Tensor of shape ({self.n_envs}, 3), got {type(action).__name__}")
        if action.shape != (self.n_envs, 3):
            raise ValueError(f"action has shape {tuple(action.shape)}; expected ({self.n_envs}, 3) = (n_envs, xyz)")
        if not torch.isfinite(action).all():
            bad = (~torch.isfinite(action).all(-1)).nonzero()[:, 0].tolist()[:8]
            raise ValueError(f"action contains NaN or inf (envs {bad}); actions must be finite accelerations in m/s^2")

    def _step(self, action: Tensor):
        cfg = self.cfg
        action = action.to(self.device, torch.float32)
        if not cfg.differentiable:
            action = action.detach()
        with self._phase("dynamics"):
            previous = self.state
            command_local = dynamics.clip_command(action, self.params)
            command = local_to_world(command_local, yaw_rotation(previous.heading))
            state = dynamics.step(previous, command, self.params, cfg.dynamics)
        with self._phase("reward"):
            clearance = self.scene.sdf(state.position[:, None])[:, 0]
            collided = clearance <= cfg.drone_radius
            reward, terms = navigation_reward(
                state, previous.thrust, command, collided, self.scene, self.max_speed, cfg.reward
            )
            distance = (state.position - self.scene.target).detach().norm(dim=-1)
            outside = ((state.position < self.scene.arena_low) | (state.position > self.scene.arena_high)).any(-1)
            success = (distance <= cfg.success_radius) & ~collided
            self.episode_step += 1
            time_out = self.episode_step >= self.max_episode_steps
            terminated = collided
            truncated = ~collided & (success | time_out | outside)
            speed = state.velocity.detach().norm(dim=-1)
            self.path_length += (state.position - previous.position).detach().norm(dim=-1)
            self.peak_speed = torch.maximum(self.peak_speed, speed)
            self.speed_sum += speed
            self.episode_return += reward.detach()
        self.state = state
        obs = self._observe(state, self.scene, self.mount, self.max_speed)
        done = terminated | truncated
        info: dict = {"reward_terms": terms, "final_observation": obs, "success": success, "collision": collided}
        done_ids = done.nonzero()[:, 0]
        if done_ids.numel():
            info["episode"] = self._episode_record(done_ids, success, collided, time_out, outside)
            obs = {key: value.clone() for key, value in obs.items()}
            self._reset_envs(done_ids)
            fresh = self._observe(
                self.state.take(done_ids),
                self.scene.take(done_ids), self.mount[done_ids], self.max_speed[done_ids],
            )
            for key, value in fresh.items():
                obs[key][done_ids] = value
        self.obs = obs
        return obs, reward, terminated, truncated, info

    def _episode_record(self, ids: Tensor, success: Tensor, collided: Tensor, time_out: Tensor, outside: Tensor):
        steps = self.episode_step[ids]
        duration = steps.float() * self.dt
        return {
            "env_ids": ids,
            "return": self.episode_return[ids].clone(),
            "length": steps.clone(),
            "time": duration,
            "success": success[ids],
            "collision": collided[ids],
            "time_out": time_out[ids] & ~success[ids] & ~collided[ids],
            "out_of_arena": outside[ids] & ~success[ids] & ~collided[ids],
            "path_length": self.path_length[ids].clone(),
            "peak_speed": self.peak_speed[ids].clone(),
            "mean_speed": self.speed_sum[ids] / steps.float(),
            "max_speed": self.max_speed[ids].clone(),
        }

    def _sample_mount(self, n: int) -> Tensor:
        if self.camera is None:
            return torch.eye(3, device=self.device).expand(n, 3, 3).clone()
        return self.camera.sample_mount(n, self.generator)

    def _reset_envs(self, ids: Tensor) -> None:
        n = ids.numel()
        scene = generate_scene(self.cfg.scene, n, self.generator, self.device)
        self.scene.put(ids, scene)
        params = DynamicsParams.sample(self.cfg.dynamics, n, self.generator, self.device)
        for name in ("drag", "lag", "acc_low", "acc_high"):
            getattr(self.params, name)[ids] = getattr(params, name)
        self.mount[ids] = self._sample_mount(n)
        low, high = self.cfg.max_speed
        self.max_speed[ids] = low + (high - low) * torch.rand(n, generator=self.generator, device=self.device)
        heading = scene.target[:, :2] - scene.start[:, :2]
        heading = heading / heading.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        hover = torch.zeros(n, 3, device=self.device)
        hover[:, 2] = self.cfg.dynamics.gravity
        fresh = QuadState(scene.start, torch.zeros(n, 3, device=self.device), hover, heading)
        mask = torch.zeros(self.n_envs, dtype=torch.bool, device=self.device)
        mask[ids] = True
        self.state = self.state.where(mask, _scatter_state(fresh, ids, self.n_envs, self.state))
        for buffer in (self.episode_step, self.episode_return, self.path_length, self.peak_speed, self.speed_sum):
            buffer[ids] = 0

    def _observe(self, state: QuadState, scene: Scene, mount: Tensor, max_speed: Tensor) -> dict[str, Tensor]:
        obs = {
            "proprioception": proprioception(state, scene.target, max_speed),
            "privileged": self._privileged(state, scene, max_speed),
        }
        if self.camera is not None:
            with self._phase("camera"):
                origin, rotation = self.camera.pose(state.position, body_rotation(state.thrust, state.heading), mount)
                obs["depth"] = self.camera.render(scene, origin.detach(), rotation.detach())
        return obs

    def _privileged(self, state: QuadState, scene: Scene, max_speed: Tensor) -> Tensor:
        """[target offset, velocity, thrust, body z] (local), v_max, height, then per nearest obstacle the
        local offset to its nearest point and a presence flag (offsets beyond 5 m are shortened to 5 m)."""
        frame = yaw_rotation(state.heading)
        up = body_rotation(state.thrust, state.heading)[:, :, 2]
        vectors = torch.stack([scene.target - state.position, state.velocity, state.thrust, up], 1)
        parts = [world_to_local(vectors, frame).flatten(1), max_speed[:, None],
                 (state.position[:, 2] - scene.ground_height)[:, None]]
        k = self.cfg.privileged_obstacles
        if k:
            n = state.position.shape[0]
            features = torch.zeros(n, k, 4, device=self.device)
            total = scene.obstacle_mask.shape[1]
            if total:
                sdf = scene.obstacle_sdf(state.position[:, None])[:, 0]
                m = min(k, total)
                closest = torch.topk(-sdf, m, dim=1).indices
                nearest = scene.obstacle_nearest(state.position[:, None])[:, 0]
                offsets = nearest.gather(1, closest[..., None].expand(-1, -1, 3)) - state.position[:, None]
                offsets = world_to_local(offsets, frame)
                offsets = offsets * torch.clamp(5.0 / safe_norm(offsets, keepdim=True), max=1.0)
                present = scene.obstacle_mask.gather(1, closest)
                features[:, :m, :3] = torch.where(present[..., None], offsets, 0.0)
                features[:, :m, 3] = present.float()
            parts.append(features.flatten(1))
        return torch.cat(parts, -1)


def _scatter_state(fresh: QuadState, ids: Tensor, n: int, like: QuadState) -> QuadState:
    """A full-batch state holding ``fresh`` at ``ids`` (other rows copied from ``like``, detached)."""
    out = like.detach()
    out = QuadState(out.position.clone(), out.velocity.clone(), out.thrust.clone(), out.heading.clone())
    out.position[ids], out.velocity[ids], out.thrust[ids], out.heading[ids] = (
        fresh.position, fresh.velocity, fresh.thrust, fresh.heading
    )
    return out
