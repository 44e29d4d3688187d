"""Vision-based navigation to a target (MAD paper section III-A): observation, reward eq. (3)-(6), resets.

Batched and torch-native: ``reset() -> obs`` and ``step(action) -> (obs, reward, terminated, truncated, info)`` on
``[n_envs, ...]`` tensors, with automatic per-env reset (the pre-reset observation is in
``info["final_observation"]`` and the pre-reset :class:`QuadState` it was rendered from in ``info["final_state"]``;
``env.state`` after ``step`` already holds the reset state of the envs that finished). Actions are desired thrust
accelerations (m/s^2) in the local frame, clipped to ``env.action_low`` / ``env.action_high``.

Episode ends: collision (the drone sphere of ``drone_radius`` touches an obstacle or the ground) and leaving the
arena *terminate* (no flight continues past them: a learner bootstrapping there would value an exit like a clean
flight on, and with the survival bonus per step, an exit over the obstacles would pay); the time limit *truncates*
(a learner should bootstrap there). ``success_rule`` says what a success is: ``"arrival"`` (default) reaching the
target (within ``success_radius``, without collision), which truncates the episode; ``"hold"`` (DiffAero's rule)
being within ``success_radius`` when the time limit ends the flight, which goes on past the first arrival. Every
episode record carries ``arrival_time``, the time of the first arrival (NaN if none), and ``final_distance``, the
distance to the target when the episode ended. ``info["episode"]`` holds a record row per env, ``done`` marking
the rows whose episode ended with this step (present when one did; always with ``sync_free``, see the config).
Time alignment: the observation returned by ``step`` is rendered from the state *after* the step, and the reward
scores that same transition.
"""

from __future__ import annotations

import time
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor

from mad.config import ConfigError, check_bool, check_choice, check_interval, check_range
from mad.envs.curriculum import Curriculum, CurriculumConfig
from mad.sim import dynamics, tensors
from mad.sim.camera import Camera, CameraConfig
from mad.sim.dynamics import DynamicsConfig, DynamicsParams, QuadState
from mad.sim.frames import body_rotation, local_to_world, world_to_local, yaw_rotation
from mad.sim.fusion import REFERENCE_MAPS, HitFusion
from mad.sim.geometry import safe_norm
from mad.sim.gridmap import Grid, GridConfig, occupancy
from mad.sim.scene import Scene, SceneConfig, generate_scene
from mad.sim.visibility_history import make_history, restart_where

PROPRIOCEPTION_DIM = 9
PRIVILEGED_HEIGHT = 13  # index of the height above the ground in the privileged state
SUCCESS_RULES = ("arrival", "hold")
# per-env episode buffers that restart at 0 (the running minimum min_clearance restarts at inf)
EPISODE_SUMS = ("episode_step", "episode_return", "path_length", "arrival_step", "peak_speed", "speed_sum")
EPISODE_STATE = ("scene", "params", "mount", "max_speed", "state", *EPISODE_SUMS, "min_clearance")  # per env
REWARD_TERMS = (
    "survival", "collision", "velocity", "position", "height", "approach", "avoid", "jerk", "exit", "progress",
    "arrival", "proximity",
)  # fmt: skip


@dataclass
class RewardConfig:
    """Weights of paper eq. (3); the survival term is the constant r_srvl = ``survival`` per step.

    ``exit`` is not in the paper: the weight of -1 on a step that leaves the arena without colliding. The paper does
    not say what leaving costs; at the default 0 an exit only ends the flight. At 5 the ``cpu`` Dreamers stopped
    leaving the margin-free arena sideways and hovered instead (docs/agents.md).

    ``progress`` is not in the paper either (default 0): the weight of the speed toward the target, ``v . (target -
    p) / |target - p|`` (m/s), the rate at which the distance to the target shrinks (so its sum over a flight is the
    distance covered toward the target, a potential-based shaping). Why: under the paper's weights a hover earns
    about +0.26 per step, and a flight toward the target must beat that before it pays. Uncapped, it also pays for
    speed beyond the target velocity: at 0.1 per m/s a 9 m/s flight nets ~0.5 per step more than one at a 3 m/s
    target speed after the velocity term, and the MAD-Dreamer runs of issue 23 went through such phases (6-9.5 m/s
    where 1.5-3 were asked, ending by leaving the arena). ``progress_capped`` caps the rate at the target speed
    ``|v_tar|`` of eq. (2), which also shrinks near the target (the sum is then no longer the distance covered).

    ``arrival`` is not in the paper either (default 0): the weight of +1 on a step that ends at the target (within
    ``env.success_radius``, without collision): under the arrival rule the one step that ends a successful flight,
    under the hold rule every step spent there. Why: ``position`` (exp(-distance)) pays a hover a metre from the
    target almost what it pays the arrival, and the ``cpu`` MAD-Dreamers' flights settled 1-3 m short of it. Alone
    it did not stop that; the ``cpu`` preset adopts it with a 0.99 discount (docs/agents.md).

    ``proximity`` is not in the paper either (default 0): the weight of ``-max(0, 1 - clearance /
    proximity_distance)`` per step, the share of ``proximity_distance`` (m) by which the drone's centre is inside
    it, to the nearest obstacle surface (the ground not counted). Why: the ``cpu`` MAD-Dreamers end half their
    cluttered flights in a collision, and their world models foresee a crash poorly (under 0.66 probability one
    step ahead, its penalty predicted 3-6x too small, README "Termination foresight"); a penalty that ramps up with
    the position relative to the obstacles, which the occupancy map holds, is a smooth target for the reward head
    and a gradient away from obstacles for the dynamics-gradient actor before the crash.
    """

    survival: float = 0.3
    collision: float = 5.0
    velocity: float = 0.06
    position: float = 0.5
    height: float = 0.2
    approach: float = 0.6
    avoid: float = 0.3
    jerk: float = 0.005
    exit: float = 0.0
    progress: float = 0.0
    progress_capped: bool = False  # the progress rate at most the target speed |v_tar| (see above)
    arrival: float = 0.0
    proximity: float = 0.0
    proximity_distance: float = 1.0  # clearance (m) below which the proximity term charges (see above)

    def __post_init__(self) -> None:
        for name in REWARD_TERMS:
            check_range(f"reward.{name}", getattr(self, name), 0.0, 1e3)
        check_bool("reward.progress_capped", self.progress_capped)
        check_range("reward.proximity_distance", self.proximity_distance, 1e-3, 100.0)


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
    success_radius: float = 0.5  # within this distance of the target counts as at the target (m)
    success_rule: str = "arrival"  # "arrival": reaching the target ends the flight; "hold": at the target at the end
    drone_radius: float = 0.2  # collision sphere (m)
    privileged_obstacles: int = 8  # nearest obstacles described in the privileged critic state
    differentiable: bool = False  # keep the autograd graph through steps (SHAC); call env.detach() to cut it
    compile: bool = False  # torch.compile the camera kernels (same output; compiles once, cached on disk)
    grid_maps: bool = False  # add robocentric "occupancy" and "visibility" maps [n, V] bool to the observation
    grid: GridConfig = field(default_factory=GridConfig)
    reference_maps: bool = False  # also "fusion" / "fusion_no_ground" (mad.sim.fusion): classical occupancy references
    curriculum: CurriculumConfig = field(default_factory=CurriculumConfig)  # training only (mad.envs.curriculum)
    # Fixed-shape kernels that never read device values on the host (for GPUs: the step queues its kernels without
    # waiting); null: on when env.device is CUDA (without reference maps). Same maps and depth; on the CPU the
    # culled kernels are faster. New episodes are then drawn for every env at every step and kept where one ended.
    sync_free: bool | None = None

    def __post_init__(self) -> None:
        check_range("env.n_envs", self.n_envs, 1, 1 << 22)
        check_interval("env.max_speed", self.max_speed, 0.1, 50.0)
        check_range("env.episode_time", self.episode_time, self.dynamics.dt, 3600.0)
        check_range("env.success_radius", self.success_radius, 0.01, 10.0)
        check_choice("env.success_rule", self.success_rule, SUCCESS_RULES)
        check_range("env.drone_radius", self.drone_radius, 0.0, 2.0)
        check_range("env.privileged_obstacles", self.privileged_obstacles, 0, 256)
        if self.grid_maps and not self.render_depth:
            raise ConfigError("env.grid_maps=true needs the camera: the visibility map is built from the depth image")
        if self.reference_maps and not self.grid_maps:
            raise ConfigError("env.reference_maps=true needs env.grid_maps=true (the references are scored on them)")
        if not (self.device == "cpu" or self.device.startswith("cuda")):
            raise ConfigError(f"env.device={self.device!r} is not allowed; use cpu or cuda[:index]")
        if self.sync_free and self.reference_maps:
            raise ConfigError(
                "env.sync_free=true cannot build env.reference_maps (per-env point sets in host loops); "
                "set one of them to false"
            )


def target_velocity(position: Tensor, target: Tensor, max_speed: Tensor) -> Tensor:
    """Paper eq. (2): the offset to the target, scaled down to at most ``max_speed`` [n] in norm."""
    offset = target - position
    return offset / torch.clamp(safe_norm(offset, keepdim=True) / max_speed[:, None], min=1.0)


def proprioception(state: QuadState, target: Tensor, max_speed: Tensor) -> Tensor:
    """The 9-d sensory vector [v_tar, v, body z] in the local frame: [n, 9]."""
    up = body_rotation(state.thrust, state.heading)[:, :, 2]
    return local_observation(state.position, state.velocity, up, state.heading, target, max_speed)


def local_observation(
    position: Tensor, velocity: Tensor, up: Tensor, heading: Tensor, target: Tensor, max_speed: Tensor
) -> Tensor:
    """[v_tar, v, body z] [n, 9] in the local frame of ``heading`` [n, 2] from world-frame position, velocity, body z
    axis ``up`` and target [n, 3] and the desired max speed [n]: the observation function a deployed policy
    computes from odometry (ported in :mod:`mad.deploy.runtime`)."""
    world = torch.stack([target_velocity(position, target, max_speed), velocity, up], 1)  # [n, 3, 3]
    return world_to_local(world, yaw_rotation(heading)).reshape(-1, PROPRIOCEPTION_DIM)


def navigation_reward(
    state: QuadState,
    previous_thrust: Tensor,
    command: Tensor,
    collided: Tensor,
    outside: Tensor,
    arrived: Tensor,
    scene: Scene,
    max_speed: Tensor,
    weights: RewardConfig,
    clearance: Tensor | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Paper eq. (3)-(6), plus the exit, progress, arrival and proximity terms, for the transition that ended in
    ``state`` (``collided``, ``outside`` the arena, ``arrived`` at the target [n] bool; ``clearance`` [n] to the
    nearest obstacle surface, computed here when not given); returns (total [n], unweighted terms)."""
    p, v = state.position, state.velocity
    if clearance is None:
        clearance = obstacle_clearance(p, scene)
    target = scene.target
    desired = target_velocity(p, target, max_speed)
    progress = (v * (target - p)).sum(-1) / safe_norm(target - p)
    if weights.progress_capped:
        progress = torch.minimum(progress, safe_norm(desired))
    terms = {
        "survival": torch.full_like(p[:, 0], weights.survival),
        "collision": -collided.to(p.dtype),
        "exit": -(outside & ~collided).to(p.dtype),
        "velocity": -F.smooth_l1_loss(safe_norm(desired - v), torch.zeros_like(p[:, 0]), reduction="none"),
        "position": torch.exp(-safe_norm(p - target)),
        "height": torch.exp(-(p[:, 2] - target[:, 2]).abs()),
        "jerk": -((command - previous_thrust) ** 2).sum(-1),
        "progress": progress,
        "arrival": arrived.to(p.dtype),
        "proximity": -torch.clamp(1.0 - clearance / weights.proximity_distance, min=0.0),
    }
    terms["approach"], terms["avoid"] = approach_avoid(p, v, scene)
    total = terms["survival"] + sum(getattr(weights, name) * terms[name] for name in REWARD_TERMS[1:])
    return total, terms


def obstacle_clearance(position: Tensor, scene: Scene) -> Tensor:
    """Distance from ``position`` [n, 3] to the nearest obstacle surface (the ground not counted) [n]; inf without
    any."""
    if scene.obstacle_mask.shape[1] == 0:
        return torch.full_like(position[:, 0], torch.inf)
    return scene.obstacle_sdf(position[:, None])[:, 0].amin(-1)


def outside_arena(position: Tensor, scene: Scene) -> Tensor:
    """Whether each position [n, 3] lies outside its scene's arena box [n] (bool): leaving it ends the episode."""
    return ((position < scene.arena_low) | (position > scene.arena_high)).any(-1)


def approach_avoid(position: Tensor, velocity: Tensor, scene: Scene) -> tuple[Tensor, Tensor]:
    """r_app and r_avoid of eq. (5)-(6), taken from the obstacle with the lowest r_app (the most dangerous); with
    moving obstacles (walkers) the velocity is the drone's relative to each obstacle."""
    mask = scene.obstacle_mask
    if mask.shape[1] == 0:
        zero = torch.zeros_like(position[:, 0])
        return zero, zero
    relative = scene.obstacle_nearest(position[:, None])[:, 0] - position[:, None]  # [n, K, 3]
    distance = safe_norm(relative)
    unit = relative / distance[..., None]
    obstacle_velocity = scene.obstacle_velocity()  # walkers: the velocity relative to each obstacle counts
    velocity = velocity[:, None] if obstacle_velocity is None else velocity[:, None] - obstacle_velocity
    speed_along = (velocity * unit).sum(-1)  # v . p_rel / |p_rel|
    v_app = speed_along[..., None] * unit
    v_avoid = velocity - v_app
    approaching = (speed_along > 0) & mask
    closeness = torch.exp(-distance)
    r_app = torch.where(approaching, -safe_norm(v_app) * closeness, 0.0)
    r_avoid = torch.where(approaching, safe_norm(v_avoid) * closeness, 0.0)
    k = r_app.argmin(-1, keepdim=True)
    return r_app.gather(1, k)[:, 0], r_avoid.gather(1, k)[:, 0]


def transition(
    previous: QuadState,
    action: Tensor,
    params: DynamicsParams,
    scene: Scene,
    max_speed: Tensor,
    dynamics_cfg: DynamicsConfig,
    weights: RewardConfig,
    drone_radius: float,
    success_radius: float,
):
    """One control period: clip and rotate the local command, integrate eq. (1), score eq. (3)-(6).

    Returns (state, reward, reward terms, collided, outside the arena, reached the target, distance to the nearest
    obstacle surface [n]).
    """
    command_local = dynamics.clip_command(action, params)
    command = local_to_world(command_local, yaw_rotation(previous.heading))
    state = dynamics.step(previous, command, params, dynamics_cfg)
    reward, terms, collided, outside, success, clearance = score(
        state, previous.thrust, command, scene, max_speed, weights, drone_radius, success_radius
    )
    return state, reward, terms, collided, outside, success, clearance.detach()


def score(
    state: QuadState,
    previous_thrust: Tensor,
    command: Tensor,
    scene: Scene,
    max_speed: Tensor,
    weights: RewardConfig,
    drone_radius: float,
    success_radius: float,
):
    """The events and the reward of the state a world-frame ``command`` led to: collision (ground or obstacle
    within ``drone_radius``), exit, arrival, eq. (3)-(6). Returns (reward, reward terms, collided, outside the arena,
    reached the target, distance to the nearest obstacle surface [n])."""
    clearance = obstacle_clearance(state.position, scene)  # [n] to the nearest obstacle surface
    collided = torch.minimum(state.position[:, 2] - scene.ground_height, clearance) <= drone_radius
    outside = outside_arena(state.position, scene)
    distance = (state.position - scene.target).detach().norm(dim=-1)
    success = (distance <= success_radius) & ~collided
    reward, terms = navigation_reward(
        state, previous_thrust, command, collided, outside, success, scene, max_speed, weights, clearance
    )
    return reward, terms, collided, outside, success, clearance


def state_observation(state: QuadState, scene: Scene, max_speed: Tensor, n_obstacles: int) -> tuple[Tensor, Tensor]:
    """(proprioception [n, 9], privileged critic state [n, 14 + 4 * n_obstacles]).

    Privileged: target offset, velocity, thrust and body z (local frame), v_max, height above ground, then for the
    ``n_obstacles`` nearest obstacles the local offset to their nearest point (shortened to at most 5 m) and a
    presence flag (zeros where a scene has fewer obstacles).
    """
    frame = yaw_rotation(state.heading)
    up = body_rotation(state.thrust, state.heading)[:, :, 2]
    vectors = torch.stack([scene.target - state.position, state.velocity, state.thrust, up], 1)  # [n, 4, 3]
    height = state.position[:, 2] - scene.ground_height
    parts = [world_to_local(vectors, frame).flatten(1), max_speed[:, None], height[:, None]]
    total = scene.obstacle_mask.shape[1]
    if n_obstacles:
        m = min(n_obstacles, total)
        features = torch.zeros(state.position.shape[0], 0, 4, device=state.position.device)
        if m:
            sdf = scene.obstacle_sdf(state.position[:, None])[:, 0]
            closest = torch.topk(-sdf, m, dim=1).indices
            nearest = scene.obstacle_nearest(state.position[:, None])[:, 0]
            offsets = nearest.gather(1, closest[..., None].expand(-1, -1, 3)) - state.position[:, None]
            offsets = world_to_local(offsets, frame)
            offsets = offsets * torch.clamp(5.0 / safe_norm(offsets, keepdim=True), max=1.0)
            present = scene.obstacle_mask.gather(1, closest)
            features = torch.cat([torch.where(present[..., None], offsets, 0.0), present[..., None].float()], -1)
        parts.append(F.pad(features, (0, 0, 0, n_obstacles - m)).flatten(1))
    return proprioception(state, scene.target, max_speed), torch.cat(parts, -1)


class NavigationEnv:
    """Batched navigation task over :mod:`mad.sim` (see the module docstring for the API)."""

    def __init__(self, cfg: NavigationConfig) -> None:
        self.cfg = cfg
        if cfg.device.startswith("cuda") and not torch.cuda.is_available():
            raise ConfigError(f"env.device={cfg.device!r}: no CUDA device is available here (use env.device=cpu)")
        self.device = torch.device(cfg.device)
        self.n_envs = cfg.n_envs
        self.dt = cfg.dynamics.dt
        self.max_episode_steps = max(1, round(cfg.episode_time / self.dt))
        self.generator = torch.Generator(device=self.device).manual_seed(cfg.seed)
        auto = self.device.type == "cuda" and not cfg.reference_maps
        self.sync_free = auto if cfg.sync_free is None else cfg.sync_free
        kernels = {"compile": cfg.compile, "sync_free": self.sync_free}
        self.camera = Camera(cfg.camera, self.device, **kernels) if cfg.render_depth else None
        self.profile: dict[str, float] | None = None  # set to {} to accumulate seconds per phase
        self.grid = Grid(cfg.grid, self.device, **kernels) if cfg.grid_maps else None
        self.visibility = make_history(self.grid, self.n_envs) if self.grid is not None else None
        self.fusion = HitFusion(self.grid, self.n_envs) if cfg.reference_maps else None
        compiled = torch.compile if cfg.compile else (lambda fn: fn)
        self._transition = compiled(transition)
        self._state_observation = compiled(state_observation)
        n = self.n_envs
        self.curriculum = Curriculum(cfg.curriculum, self.device)
        self._pool: EpisodeSpec | None = None  # pre-sampled episodes, drawn in order by resets
        self._pool_next = 0
        spec = self._draw_episodes(n)
        self.scene: Scene = spec.scene
        self.params: DynamicsParams = spec.params
        self.mount: Tensor = spec.mount  # [n, 3, 3] body_from_camera
        self.max_speed: Tensor = spec.max_speed  # [n] desired max speed of eq. (2)
        zeros = torch.zeros(n, 3, device=self.device)
        self.state = QuadState(zeros, zeros, zeros, torch.zeros(n, 2, device=self.device))
        self.episode_step = torch.zeros(n, dtype=torch.long, device=self.device)
        self.episode_return = torch.zeros(n, device=self.device)
        self.path_length = torch.zeros(n, device=self.device)
        self.arrival_step = torch.zeros(n, dtype=torch.long, device=self.device)  # 0: not at the target yet
        self.peak_speed = torch.zeros(n, device=self.device)
        self.speed_sum = torch.zeros(n, device=self.device)
        self.min_clearance = torch.full((n,), torch.inf, device=self.device)  # drone sphere to obstacles (m)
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
        if self.grid is not None:
            for key in ("occupancy", "visibility", *(REFERENCE_MAPS if self.cfg.reference_maps else ())):
                shapes[key] = (self.grid.n_voxels,)
        return shapes

    # ------------------------------------------------------------------------------------------- API
    def reset(self) -> dict[str, Tensor]:
        """Reset every env (new scenes) and return the first observation."""
        with self._grad_context():
            spec = self._draw_episodes(self.n_envs)
            everyone = torch.arange(self.n_envs, device=self.device)
            self._install(everyone, spec, self._start_state(spec))
            for builder in (self.visibility, self.fusion):
                if builder is not None:
                    builder.reset(everyone)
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
        if self.obs is None:
            raise RuntimeError("call env.reset() before env.detach()")
        self.state = self.state.detach()
        self.obs = {key: value.detach() for key, value in self.obs.items()}

    def privileged_state(self) -> Tensor:
        """Full state for asymmetric critics: [n, privileged_dim] (see :func:`state_observation`)."""
        return self.obs["privileged"]

    def state_dict(self) -> dict:
        """Everything that decides how the env goes on (the running episodes, their counters, the visibility
        history, the episodes drawn ahead, the curriculum, the generator): a run resumed from it steps as the
        uninterrupted one would (the env must have been built from the same config)."""
        if self.obs is None:
            raise RuntimeError("call env.reset() before env.state_dict()")
        pool = None if self._pool is None else tensors.state(self._pool)
        return {
            "n_envs": self.n_envs,
            "generator": self.generator.get_state(),
            "curriculum": self.curriculum.state_dict(),
            "pool": pool,
            "pool_next": self._pool_next,
            **{name: tensors.state(getattr(self, name)) for name in EPISODE_STATE},
            "obs": {key: value.detach().clone() for key, value in self.obs.items()},
            "visibility": None if self.visibility is None else [t.clone() for t in self.visibility.state],
            "fusion": None if self.fusion is None else self.fusion.state_dict(),
        }

    def load_state_dict(self, state: dict) -> None:
        """Continue from :meth:`state_dict` of an env built from the same config."""
        if int(state["n_envs"]) != self.n_envs:
            raise ValueError(f"the saved env state has {state['n_envs']} envs, this env {self.n_envs} (env.n_envs?)")
        self.generator.set_state(state["generator"])
        self.curriculum.load_state_dict(state["curriculum"])
        template = EpisodeSpec(self.scene, self.params, self.mount, self.max_speed)
        self._pool = tensors.from_state(template, state["pool"])
        self._pool_next = int(state["pool_next"])
        for name in EPISODE_STATE:
            setattr(self, name, tensors.from_state(getattr(self, name), state[name]))
        self.obs = dict(state["obs"])
        if self.visibility is not None:
            for current, saved in zip(self.visibility.state, state["visibility"], strict=True):
                current.copy_(saved)
        if self.fusion is not None:
            self.fusion.load_state_dict(state["fusion"])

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
        finite = torch.isfinite(action).all(-1)
        if self.sync_free:  # checked on the device: a GPU reports it at its next synchronisation
            torch._assert_async(
                finite.all(), "action contains NaN or inf; actions must be finite accelerations in m/s^2"
            )
        elif not finite.all():
            bad = (~finite).nonzero()[:, 0].tolist()[:8]
            raise ValueError(f"action contains NaN or inf (envs {bad}); actions must be finite accelerations in m/s^2")

    def _step(self, action: Tensor):
        cfg = self.cfg
        action = action.to(self.device, torch.float32)
        if not cfg.differentiable:
            action = action.detach()
        previous = self.state
        if self.scene.walkers is not None:  # the walkers move on: the step ends among them at their new places
            self.scene = self.scene.at_time((self.episode_step + 1).to(self.state.position.dtype) * self.dt)
        with self._phase("physics"):
            state, reward, terms, collided, outside, arrived, clearance = self._transition(
                previous,
                action,
                self.params,
                self.scene,
                self.max_speed,
                cfg.dynamics,
                cfg.reward,
                cfg.drone_radius,
                cfg.success_radius,
            )
        with self._phase("bookkeeping"):
            self.episode_step += 1
            time_out = self.episode_step >= self.max_episode_steps
            first = arrived & (self.arrival_step == 0)
            self.arrival_step = torch.where(first, self.episode_step, self.arrival_step)
            if cfg.success_rule == "arrival":
                success = arrived
                terminated = collided | (outside & ~success)
                truncated = ~terminated & (success | time_out)
            else:
                terminated = collided | outside
                truncated = ~terminated & time_out
                success = arrived & truncated
            speed = state.velocity.detach().norm(dim=-1)
            self.path_length += (state.position - previous.position).detach().norm(dim=-1)
            self.peak_speed = torch.maximum(self.peak_speed, speed)
            self.speed_sum += speed
            self.min_clearance = torch.minimum(self.min_clearance, clearance - cfg.drone_radius)
            self.episode_return += reward.detach()
            self.state = state
        done = terminated | truncated
        info: dict = {"reward_terms": terms, "final_state": state, "success": success, "collision": collided}
        if self.sync_free:
            info["episode"] = self._episode_record(done, success, collided, time_out, outside)
            self.curriculum.record(success, done)
            self.obs = obs = self._restart_where(done, state, info)
            return obs, reward, terminated, truncated, info
        done_ids = done.nonzero()[:, 0]
        if done_ids.numel() == 0:
            obs = self._observe(state, self.scene, self.mount, self.max_speed)
            info["final_observation"] = obs
        else:
            info["episode"] = self._episode_record(done, success, collided, time_out, outside)
            if self.curriculum.record(success[done_ids]):
                self._pool = None  # the next episodes at the new difficulty
            n = self.n_envs
            spec = self._draw_episodes(done_ids.numel())
            fresh = self._start_state(spec)
            both = self._observe_ends_and_starts(state, spec, fresh, fresh_ids=done_ids)
            info["final_observation"] = {key: value[:n] for key, value in both.items()}
            obs = {key: value[:n].clone() for key, value in both.items()}
            for key, value in both.items():
                obs[key][done_ids] = value[n:]
            self._install(done_ids, spec, fresh)
        self.obs = obs
        return obs, reward, terminated, truncated, info

    def _observe_ends_and_starts(self, state: QuadState, spec: EpisodeSpec, fresh: QuadState, **restart):
        """One observation pass over the pre-reset batch (rows ``[:n]``) and the new episodes' first states
        ``fresh`` of ``spec`` (rows ``[n:]``); ``restart``: the ``fresh_ids`` or ``finished`` of :meth:`_observe`."""
        return self._observe(
            tensors.cat(state, fresh),
            tensors.cat(self.scene, spec.scene),
            torch.cat([self.mount, spec.mount]),
            torch.cat([self.max_speed, spec.max_speed]),
            **restart,
        )

    def _episode_record(self, done: Tensor, success: Tensor, collided: Tensor, time_out: Tensor, outside: Tensor):
        """Every env's episode so far [n] (``done``: the envs whose episode ended with this step; the other rows
        describe unfinished episodes and are to be ignored)."""
        steps = self.episode_step.clone()
        return {
            "done": done,
            "return": self.episode_return.clone(),
            "length": steps,
            "time": steps.float() * self.dt,
            "success": success,
            "collision": collided,
            # exactly one end reason per episode, by precedence: collision, success, out of arena, time out
            "out_of_arena": outside & ~success & ~collided,
            "time_out": time_out & ~outside & ~success & ~collided,
            "path_length": self.path_length.clone(),
            "final_distance": (self.state.position - self.scene.target).detach().norm(dim=-1),
            "arrival_time": torch.where(self.arrival_step > 0, self.arrival_step.float() * self.dt, torch.nan),
            "peak_speed": self.peak_speed.clone(),
            "mean_speed": self.speed_sum / steps.float(),
            "min_clearance": self.min_clearance.clone(),
            "max_speed": self.max_speed.clone(),
            "difficulty": self.curriculum.level.float().expand(self.n_envs).clone(),
        }

    def _restart_where(self, done: Tensor, state: QuadState, info: dict) -> dict[str, Tensor]:
        """The reset of the sync-free step: a new episode drawn for every env, started where ``done`` [n]; one
        observation pass over every env's last state and every new episode's first (2n rows), merged by
        ``done``. Returns the observation; ``info["final_observation"]`` gets the last states' one."""
        n = self.n_envs
        spec = self._sample_episodes(n)
        fresh = self._start_state(spec)
        both = self._observe_ends_and_starts(state, spec, fresh, finished=done)
        info["final_observation"] = {key: value[:n] for key, value in both.items()}
        obs = {key: tensors.where(done, value[n:], value[:n]) for key, value in both.items()}
        self.scene = tensors.where(done, spec.scene, self.scene)
        self.params = tensors.where(done, spec.params, self.params)
        self.mount = tensors.where(done, spec.mount, self.mount)
        self.max_speed = tensors.where(done, spec.max_speed, self.max_speed)
        self.state = self.state.where(done, fresh)
        for name in EPISODE_SUMS:
            setattr(self, name, torch.where(done, 0, getattr(self, name)))
        self.min_clearance = torch.where(done, torch.inf, self.min_clearance)
        return obs

    def _sample_episodes(self, n: int) -> EpisodeSpec:
        scene = generate_scene(self.cfg.scene, n, self.generator, self.device, self.curriculum.obstacle_fraction)
        params = DynamicsParams.sample(self.cfg.dynamics, n, self.generator, self.device)
        if self.camera is None:
            mount = torch.eye(3, device=self.device).expand(n, 3, 3).clone()
        else:
            mount = self.camera.sample_mount(n, self.generator)
        low, high = (self.curriculum.speed_scale * v for v in self.cfg.max_speed)
        max_speed = low + (high - low) * torch.rand(n, generator=self.generator, device=self.device)
        return EpisodeSpec(scene, params, mount, max_speed)

    def load_curriculum(self, state: dict) -> None:
        """Continue a curriculum (``Curriculum.state_dict`` of a saved run): the episodes not yet started are
        sampled again at its difficulty."""
        self.curriculum.load_state_dict(state)
        self._pool = None

    def gate_curriculum(self, improved: bool) -> None:
        """One validation's verdict for a gated curriculum (:meth:`Curriculum.validated`): a lowered difficulty
        redraws the episodes not yet started."""
        if self.curriculum.validated(improved):
            self._pool = None

    def _draw_episodes(self, n: int) -> EpisodeSpec:
        """The next ``n`` episodes of a pool sampled ``n_envs`` at a time: resets of a few envs per step cost a
        slice instead of a generator call; the sequence stays a deterministic function of the seed."""
        if self._pool is None or self._pool_next + n > self._pool.max_speed.shape[0]:
            self._pool, self._pool_next = self._sample_episodes(max(n, self.n_envs)), 0
        ids = torch.arange(self._pool_next, self._pool_next + n, device=self.device)
        self._pool_next += n
        return tensors.take(self._pool, ids)

    def _start_state(self, spec: EpisodeSpec) -> QuadState:
        """Hovering at the start, at rest, facing the target."""
        scene, n = spec.scene, spec.max_speed.shape[0]
        heading = scene.target[:, :2] - scene.start[:, :2]
        heading = heading / heading.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        hover = torch.zeros(n, 3, device=self.device)
        hover[:, 2] = self.cfg.dynamics.gravity
        return QuadState(scene.start, torch.zeros(n, 3, device=self.device), hover, heading)

    def _install(self, ids: Tensor, spec: EpisodeSpec, fresh: QuadState) -> None:
        """Start the episodes ``spec`` in envs ``ids`` from states ``fresh``."""
        if self.cfg.differentiable:
            # Earlier steps' autograd graph may have saved these tensors: write the reset into copies, not in place.
            self.scene, self.params = tensors.clone(self.scene), tensors.clone(self.params)
            self.mount, self.max_speed = self.mount.clone(), self.max_speed.clone()
        self.scene.put(ids, spec.scene)
        tensors.put(self.params, ids, spec.params)
        self.mount[ids] = spec.mount
        self.max_speed[ids] = spec.max_speed
        state = tensors.clone(self.state.detach())
        tensors.put(state, ids, fresh)
        mask = torch.zeros(self.n_envs, dtype=torch.bool, device=self.device)
        mask[ids] = True
        self.state = self.state.where(mask, state)  # keeps the graph of the envs that go on
        for name in EPISODE_SUMS:
            getattr(self, name)[ids] = 0
        self.min_clearance[ids] = torch.inf

    def _observe(
        self,
        state: QuadState,
        scene: Scene,
        mount: Tensor,
        max_speed: Tensor,
        fresh_ids: Tensor | None = None,
        finished: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Observation of ``state``: one row per env, then (when ``fresh_ids`` is given) one row per new episode
        starting in the envs ``fresh_ids``, or (``finished`` [n] bool) one row per env of which the new
        episodes of the envs ``finished`` start. The map builders (visibility history, references) take the
        envs' frames, then restart for the new episodes with their first frames."""
        with self._phase("observation"):
            proprio, privileged = self._state_observation(state, scene, max_speed, self.cfg.privileged_obstacles)
        obs = {"proprioception": proprio, "privileged": privileged}
        if self.camera is None:
            return obs
        with self._phase("camera"):
            origin, rotation = self.camera.pose(state.position, body_rotation(state.thrust, state.heading), mount)
            origin, rotation = origin.detach(), rotation.detach()
            obs["depth"] = self.camera.render(scene, origin, rotation)
        if self.grid is not None:
            with self._phase("grids"):
                position, frame = state.position.detach(), yaw_rotation(state.heading.detach())
                obs["occupancy"] = occupancy(self.grid, scene, position, frame)
                frames = (obs["depth"], self.camera, origin, rotation, position, frame)
                if finished is not None:
                    obs["visibility"] = restart_where(self.visibility, finished, *frames)
                elif fresh_ids is None:
                    obs["visibility"] = self.visibility.update(*frames)
                    if self.fusion is not None:
                        obs.update(self.fusion.update(*frames))
                else:
                    obs["visibility"] = self.visibility.restart(fresh_ids, *frames)
                    if self.fusion is not None:
                        obs.update(self.fusion.restart(fresh_ids, *frames))
        return obs


@dataclass
class EpisodeSpec:
    """What a reset samples for each env: the scene, dynamics parameters, camera mount and desired max speed."""

    scene: Scene
    params: DynamicsParams
    mount: Tensor  # [n, 3, 3]
    max_speed: Tensor  # [n]
