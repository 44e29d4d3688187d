"""The planners as policies of a :class:`~mad.envs.navigation.NavigationEnv` (``planner(env) -> Policy``).

A policy here reads what its planner is allowed to know from the env at call time, beside the observation:
the vehicle's odometry (``env.state``: position, velocity, thrust, heading), its command limits, the goal and the
geofence (the arena box and the ground height). The ``privileged`` planner also reads the true obstacles
(``env.scene``); the ``depth`` planner only the observation's depth frame and the camera's pose, which the
odometry and the camera mount give.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from mad.envs.navigation import NavigationEnv
from mad.envs.policies import Policy
from mad.planners.depth_map import DepthClearanceMap
from mad.planners.primitives import PlannerConfig, PrimitivePlanner
from mad.sim.frames import body_rotation

PLANNERS = ("privileged", "depth")


def make_planner(name: str, cfg: PlannerConfig | None = None) -> Callable[[NavigationEnv], Policy]:
    """``planner(env) -> Policy`` of the planner ``name`` (one of :data:`PLANNERS`)."""
    if name not in PLANNERS:
        raise ValueError(f"planner {name!r} is not known; choose one of {', '.join(PLANNERS)}")
    cfg = cfg or PlannerConfig()
    return (lambda env: PrivilegedPolicy(env, cfg)) if name == "privileged" else (lambda env: DepthPolicy(env, cfg))


class _PlannerPolicy:
    """What both planners share: episode resets, the geofence, the goal check and the planner call."""

    def __init__(self, env: NavigationEnv, cfg: PlannerConfig) -> None:
        self.env, self.cfg = env, cfg
        self.planner = PrimitivePlanner(cfg, env.cfg.dynamics, env.cfg.drone_radius, env.n_envs, env.device)
        self.started = False
        self.unreachable = torch.zeros(env.n_envs, dtype=torch.bool, device=env.device)

    @property
    def status(self) -> Tensor:
        """Per-env planner status (:data:`mad.planners.primitives.STATUS_NAMES`) of the last step."""
        return self.planner.status

    def _geofence(self) -> tuple[Tensor, Tensor, Tensor]:
        scene = self.env.scene
        return scene.arena_low, scene.arena_high, scene.ground_height

    def _outside_geofence(self, points: Tensor) -> Tensor:
        low, high, ground = self._geofence()
        return (
            (points[:, :2] < low[:, :2]).any(-1) | (points[:, :2] > high[:, :2]).any(-1)
            | (points[:, 2] < ground + self.cfg.min_height) | (points[:, 2] > high[:, 2] - self.cfg.ceiling_margin)
        )  # fmt: skip

    def _start(self, ids: Tensor) -> None:
        """New episodes in envs ``ids``."""
        self.planner.reset(ids, self.env.state.velocity[ids])

    def __call__(self, obs: dict[str, Tensor]) -> Tensor:
        env = self.env
        if not self.started:
            self._start(torch.arange(env.n_envs, device=env.device))
            self.started = True
        elif "is_first" in obs and obs["is_first"].any():
            self._start(obs["is_first"].nonzero()[:, 0])
        self._sense(obs)
        return self.planner.act(
            env.state, env.params, env.scene.target, self._max_speed(), self._clearance, self._geofence(),
            self.unreachable,
        )  # fmt: skip

    def _max_speed(self) -> Tensor:
        """The speed the primitives may reach [n]: the episode's desired max speed."""
        return self.env.max_speed

    def _sense(self, obs: dict[str, Tensor]) -> None:
        """Take in the step's sensing (and update :attr:`unreachable`)."""

    def _clearance(self, samples: Tensor, lookahead: Tensor) -> Tensor:
        """Clearance (m) at primitive samples [n, C, S, 3], ``lookahead`` [S] s ahead: [n, C, S]."""
        raise NotImplementedError


class PrivilegedPolicy(_PlannerPolicy):
    """Plans on the true signed distance to the obstacles and the ground (``env.scene``), moving obstacles
    (walkers) placed where they will be at each sample's time."""

    def _start(self, ids: Tensor) -> None:
        super()._start(ids)
        target = self.env.scene.target
        blocked = self.env.scene.sdf(target[:, None])[:, 0] <= 0.0  # inside an obstacle or below the ground
        self.unreachable[ids] = (blocked | self._outside_geofence(target))[ids]

    def state_dict(self) -> dict:
        """The per-env planning state (last command, status, refused goals): what a resumed run plans on from."""
        planner = self.planner
        return {
            "started": self.started, "previous": planner.previous.clone(), "status": planner.status.clone(),
            "unreachable": self.unreachable.clone(),
        }  # fmt: skip

    def load_state_dict(self, state: dict) -> None:
        self.started = bool(state["started"])
        self.planner.previous.copy_(state["previous"])
        self.planner.status.copy_(state["status"])
        self.unreachable.copy_(state["unreachable"])

    def _clearance(self, samples: Tensor, lookahead: Tensor) -> Tensor:
        n, c, s, _ = samples.shape
        scene = self.env.scene
        if scene.walkers is None:
            return scene.sdf(samples.reshape(n, c * s, 3)).reshape(n, c, s)
        now = self.env.episode_step.to(samples.dtype) * self.env.dt  # [n] the episodes' times
        later = [scene.at_time(now + ahead).sdf(samples[:, :, k]) for k, ahead in enumerate(lookahead)]
        return torch.stack(later, -1)


class DepthPolicy(_PlannerPolicy):
    """Plans on the depth frames fused with the odometry (:class:`DepthClearanceMap`); a goal is refused once the
    map puts it within the drone radius of a seen surface (or it lies outside the geofence)."""

    def __init__(self, env: NavigationEnv, cfg: PlannerConfig) -> None:
        super().__init__(env, cfg)
        if env.camera is None:
            raise ValueError("the depth planner needs the camera: env.render_depth must be true")
        reach = self.planner.hard + cfg.comfort_margin
        self.map = DepthClearanceMap(env.scene.arena_low, env.scene.arena_high, cfg.voxel, reach)
        # Stopping from v under the tracking controller takes about v (1 / gain + 1 / lag) metres (the velocity
        # error decays with the gain's time constant behind the actuation lag): the speed whose stop fits in range.
        settle = 1.0 / cfg.tracking_gain + 1.0 / self.planner.lag
        self.range_speed = max(0.5, (env.cfg.camera.max_range - self.planner.hard) / settle)

    def _start(self, ids: Tensor) -> None:
        super()._start(ids)
        self.map.reset(ids, self.env.scene.arena_low[ids])
        self.unreachable[ids] = self._outside_geofence(self.env.scene.target)[ids]

    def _sense(self, obs: dict[str, Tensor]) -> None:
        env = self.env
        state = env.state
        origin, rotation = env.camera.pose(state.position, body_rotation(state.thrust, state.heading), env.mount)
        self.map.insert(obs["depth"], env.camera, origin, rotation)
        inside = self.map.query(env.scene.target[:, None])[:, 0] <= env.cfg.drone_radius
        self.unreachable |= inside

    def _clearance(self, samples: Tensor, lookahead: Tensor) -> Tensor:
        n, c, s, _ = samples.shape  # the map is of a static world: the lookahead does not matter
        return self.map.query(samples.reshape(n, c * s, 3)).reshape(n, c, s)

    def _max_speed(self) -> Tensor:
        speed = self.env.max_speed
        return speed.clamp_max(self.range_speed) if self.cfg.sensing_speed_limit else speed
