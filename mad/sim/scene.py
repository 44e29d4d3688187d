"""Batched scenes (obstacles, ground, start, target, arena) and their seeded generators.

A :class:`Scene` is a plain dataclass of tensors with a leading ``n_envs`` dimension; all queries are functions of
it, so every kernel is testable without an environment. Generators (all distances in metres, world frame, z up,
ground at z = 0, start near the origin and the target along +x):

- ``cluttered`` (training world): ``n_obstacles`` split evenly into floating spheres (radius 0.4-1.2), tall boxes
  standing on the ground (half-widths 0.3-0.8, height 2-6, random yaw, tilt up to 15 deg) and vertical cylinders
  (radius 0.2-0.6, height 4-8), uniform in the ``length`` x ``width`` area between start and target; obstacles
  closer than ``clearance`` to the start or the target are removed, so the count per env varies ("about 30").
- ``forest``: vertical cylinders of radius ``tree_radius`` (height 6-10), one per square cell of area ``sparsity``
  (side sqrt(sparsity)), jittered uniformly inside its cell so that neighbours never overlap; the cells tile a
  ``length`` x ``width`` area, the start lies 3 m before it and the target 3 m after it.
- ``side_walls`` (cluttered / forest, an option beyond the paper): two 0.2 m boxes along the arena's long sides,
  from the ground to the ceiling, so that drifting sideways ends in a wall the camera and the maps see (a
  collision) instead of at an invisible arena limit (an exit). Walls (these and the corridor's) are never thinned
  by a curriculum's ``obstacle_fraction``. With ``side_walls_probability`` < 1 each scene has both walls with that
  probability and none otherwise, so that a policy trained on the mixture meets the open arena too.
- ``walkers`` (any kind, an option beyond the paper's static training scenes; the paper's moving pedestrians):
  vertical cylinders (radius ``walker_radius``, height ``walker_height``: they reach above the flight heights)
  that walk at ``walker_speed`` through the space between start and target, half of them straight across it
  (crossing the start-target line at a random time in the first seconds), half back and forth along a line through
  it; see :class:`Walkers`. They are cylinders of the scene like any other (camera, grid maps, collisions, the
  reward's obstacle terms), placed at the episode's time by :meth:`Scene.at_time`, and never thinned.
- ``corridor``: a 5 m x 40 m corridor (walls and a 4 m ceiling as boxes) with obstacles (boxes or cylinders, up to
  1.6 m wide) at irregular spacing of 2.5-5 m along it; start at x = 0, target at x = 40.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from mad.config import ConfigError, check_choice, check_interval, check_range
from mad.sim import tensors
from mad.sim.frames import DEG, euler_to_matrix
from mad.sim.geometry import Boxes, Cylinders, Spheres, ground_sdf

SceneKind = Literal["cluttered", "forest", "corridor"]
SCENE_KINDS = ("cluttered", "forest", "corridor")

CORRIDOR_LENGTH = 40.0
CORRIDOR_WIDTH = 5.0
CORRIDOR_HEIGHT = 4.0


@dataclass
class SceneConfig:
    kind: SceneKind = "cluttered"
    n_obstacles: int = 30  # cluttered: total count before clearance removal
    sparsity: float = 20.0  # forest: area per tree (m^2)
    tree_radius: tuple[float, float] = (0.35, 0.45)  # forest: uniform range of tree radii (m)
    length: float = 24.0  # cluttered / forest: extent of the obstacle area along the start->target axis (m)
    width: float = 12.0  # cluttered / forest: lateral extent of the obstacle area (m)
    side_margin: float = 3.0  # cluttered / forest: obstacle-free arena beside the obstacle area, each side (m)
    clearance: float = 1.5  # cluttered: free radius around start and target (m)
    flight_height: tuple[float, float] = (1.0, 3.0)  # start / target height range (m)
    ceiling: float = 8.0  # arena top for cluttered / forest (m); leaving the arena terminates
    side_walls: bool = False  # cluttered / forest: visible walls just inside the arena's lateral limits
    side_walls_probability: float = 1.0  # with side_walls: the chance that a scene has its two walls (else none)
    walkers: int = 0  # moving cylinders (the last cylinders of the scene)
    walker_speed: tuple[float, float] = (0.5, 1.5)  # m/s
    walker_radius: tuple[float, float] = (0.25, 0.35)  # m
    walker_height: tuple[float, float] = (3.0, 4.0)  # m (above the 1-3 m start and target heights)

    def __post_init__(self) -> None:
        check_choice("scene.kind", self.kind, SCENE_KINDS)
        check_range("scene.n_obstacles", self.n_obstacles, 0, 1000)
        check_range("scene.sparsity", self.sparsity, 2.0, 1000.0)
        check_interval("scene.tree_radius", self.tree_radius, 0.01, 2.0)
        check_range("scene.length", self.length, 1.0, 1000.0)
        check_range("scene.width", self.width, 1.0, 1000.0)
        check_range("scene.side_margin", self.side_margin, 0.0, 1000.0)
        check_range("scene.clearance", self.clearance, 0.0, 10.0)
        check_interval("scene.flight_height", self.flight_height, 0.3, 100.0)
        check_range("scene.ceiling", self.ceiling, self.flight_height[1] + 0.5, 1000.0)
        check_range("scene.side_walls_probability", self.side_walls_probability, 0.0, 1.0)
        check_range("scene.walkers", self.walkers, 0, 256)
        check_interval("scene.walker_speed", self.walker_speed, 0.0, 20.0)
        check_interval("scene.walker_radius", self.walker_radius, 0.05, 2.0)
        check_interval("scene.walker_height", self.walker_height, 0.1, 100.0)
        if self.side_walls and self.kind == "corridor":
            raise ConfigError("scene.side_walls applies to cluttered and forest scenes (the corridor has its walls)")
        if self.kind == "forest" and math.sqrt(self.sparsity) < 2 * self.tree_radius[1] + 0.2:
            raise ConfigError(f"scene.sparsity={self.sparsity} is too dense for trees of radius {self.tree_radius[1]}")

    def with_side_walls(self, on: bool) -> SceneConfig:
        """This scene with side walls in every episode (``on``) or in none: an evaluation's fixed condition."""
        return dataclasses.replace(self, side_walls=on, side_walls_probability=1.0)


@dataclass
class Walkers:
    """How the last ``count`` cylinders of a scene move in the horizontal plane: along the line through ``anchor``
    with unit ``direction``, at path coordinate ``u = speed t + offset`` (m, t the episode time), placed at
    ``anchor + f(u) direction`` with ``f(u) = u`` (straight, ``half_length`` 0) or the triangle wave of amplitude
    ``half_length`` and slope +-1 (back and forth). ``velocity`` is theirs at the scene's time."""

    anchor: Tensor  # [n, M, 2]
    direction: Tensor  # [n, M, 2]
    speed: Tensor  # [n, M]
    offset: Tensor  # [n, M]
    half_length: Tensor  # [n, M]
    velocity: Tensor  # [n, M, 2]

    @property
    def count(self) -> int:
        return self.anchor.shape[1]

    def at(self, time: Tensor) -> tuple[Tensor, Tensor]:
        """Centres [n, M, 2] and velocities [n, M, 2] at episode times ``time`` [n] (s)."""
        u = self.speed * time[:, None] + self.offset
        amplitude = self.half_length.clamp_min(1e-9)
        phase = torch.remainder(u / amplitude + 1.0, 4.0)  # triangle wave: f = L (1 - |phase - 2|)
        oscillating = self.half_length > 0
        along = torch.where(oscillating, amplitude * (1.0 - (phase - 2.0).abs()), u)
        sign = torch.where(oscillating & (phase >= 2.0), -1.0, 1.0)
        centres = self.anchor + along[..., None] * self.direction
        return centres, (sign * self.speed)[..., None] * self.direction


@dataclass
class Scene:
    spheres: Spheres
    boxes: Boxes
    cylinders: Cylinders
    ground_height: Tensor  # [n]
    start: Tensor  # [n, 3]
    target: Tensor  # [n, 3]
    arena_low: Tensor  # [n, 3] leaving [arena_low, arena_high] terminates the episode
    arena_high: Tensor  # [n, 3]
    walkers: Walkers | None = None  # the last cylinders move (SceneConfig.walkers)

    @property
    def n_envs(self) -> int:
        return self.start.shape[0]

    @property
    def families(self) -> tuple[Spheres, Boxes, Cylinders]:
        return self.spheres, self.boxes, self.cylinders

    def take(self, env_ids: Tensor) -> Scene:
        return tensors.take(self, env_ids)

    def put(self, env_ids: Tensor, other: Scene) -> None:
        tensors.put(self, env_ids, other)

    def obstacle_sdf(self, points: Tensor) -> Tensor:
        """Signed distance to every obstacle (not the ground): [n, P, K_total], inf for padding."""
        return torch.cat([family.sdf(points) for family in self.families], -1)

    def obstacle_nearest(self, points: Tensor) -> Tensor:
        """Nearest surface point of every obstacle: [n, P, K_total, 3] (padding entries are meaningless)."""
        return torch.cat([family.nearest(points) for family in self.families], -2)

    def obstacle_capsules(self, origin: Tensor, reach: float) -> tuple[Tensor, Tensor, Tensor]:
        """Culling capsules of every obstacle (see ``culling_capsule``): ends [n, K_total, 3] x 2, radius."""
        parts = [family.culling_capsule(origin, reach) for family in self.families]
        return tuple(torch.cat([part[i] for part in parts], 1) for i in range(3))

    def at_time(self, time: Tensor) -> Scene:
        """The scene with its walkers placed at episode times ``time`` [n] (s): a new Scene sharing the static
        obstacles' tensors (so a graph that saved the old positions stays valid); itself without walkers."""
        if self.walkers is None:
            return self
        centres, velocity = self.walkers.at(time)
        center = torch.cat([self.cylinders.center[:, : -self.walkers.count], centres], 1)
        return dataclasses.replace(
            self,
            cylinders=dataclasses.replace(self.cylinders, center=center),
            walkers=dataclasses.replace(self.walkers, velocity=velocity),
        )

    def obstacle_velocity(self) -> Tensor | None:
        """Velocity of every obstacle [n, K_total, 3] (zero but the walkers'); None in a static scene."""
        if self.walkers is None:
            return None
        n, total = self.obstacle_mask.shape
        velocity = torch.zeros(n, total, 3, device=self.start.device, dtype=self.start.dtype)
        velocity[:, total - self.walkers.count :, :2] = self.walkers.velocity
        return velocity

    @property
    def obstacle_mask(self) -> Tensor:
        return torch.cat([family.mask for family in self.families], -1)

    def sdf(self, points: Tensor) -> Tensor:
        """Signed distance to the nearest solid, obstacles and ground: [n, P]."""
        distance = ground_sdf(points, self.ground_height)
        if self.obstacle_mask.shape[1]:
            distance = torch.minimum(distance, self.obstacle_sdf(points).amin(-1))
        return distance

    def contains(self, points: Tensor) -> Tensor:
        """Whether each point [n, P, 3] lies inside a solid (or below the ground): [n, P] bool."""
        return self.sdf(points) <= 0


def generate_scene(
    cfg: SceneConfig,
    n: int,
    generator: torch.Generator,
    device: torch.device,
    obstacle_fraction: float | Tensor = 1.0,
) -> Scene:
    """Sample ``n`` scenes of ``cfg.kind``; deterministic given the generator state. With ``obstacle_fraction`` < 1
    (a curriculum's thinner scenes) each obstacle is kept with that probability; walls always stay. A tensor
    fraction (a curriculum's level on the device) always draws the keep masks: its value is not read here."""
    if not isinstance(obstacle_fraction, Tensor):
        check_range("obstacle_fraction", obstacle_fraction, 0.0, 1.0)
    sampler = _Sampler(generator, device)
    generate = {"cluttered": _cluttered, "forest": _forest, "corridor": _corridor}[cfg.kind]
    scene = generate(cfg, n, sampler)
    if isinstance(obstacle_fraction, Tensor) or obstacle_fraction < 1.0:
        for family in scene.families:
            family.mask &= torch.rand(family.mask.shape, generator=generator, device=device) < obstacle_fraction
    if cfg.kind == "corridor":
        scene.boxes = _with_walls(scene.boxes, *_corridor_walls(n, device))
    elif cfg.side_walls:
        present = None  # [n] which scenes get walls; every one unless a probability is set (no draw then)
        if cfg.side_walls_probability < 1.0:
            present = torch.rand(n, generator=generator, device=device) < cfg.side_walls_probability
        scene.boxes = _with_walls(scene.boxes, *_side_walls(scene), present)
    if cfg.walkers:
        scene = _with_walkers(scene, cfg, sampler)
    return scene


def _with_walkers(scene: Scene, cfg: SceneConfig, s: _Sampler) -> Scene:
    """``scene`` with ``cfg.walkers`` walking cylinders appended to its cylinders, placed at time 0: anchored on
    the start-target segment (25-85 % of the way), heading anywhere; half walk straight and cross their anchor
    1-6 s into the episode, half walk back and forth (amplitude 2-5 m, random phase)."""
    n, m = scene.n_envs, cfg.walkers
    fraction = s.uniform(0.25, 0.85, n, m)
    anchor = scene.start[:, None, :2] + fraction[..., None] * (scene.target - scene.start)[:, None, :2]
    angle = s.uniform(-math.pi, math.pi, n, m)
    direction = torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    speed = s.uniform(*cfg.walker_speed, n, m)
    oscillating = torch.rand(n, m, generator=s.generator, device=s.device) < 0.5
    half_length = torch.where(oscillating, s.uniform(2.0, 5.0, n, m), 0.0)
    offset = torch.where(oscillating, s.uniform(0.0, 4.0, n, m) * half_length, -speed * s.uniform(1.0, 6.0, n, m))
    walkers = Walkers(anchor, direction, speed, offset, half_length, torch.zeros(n, m, 2, device=s.device))
    z_range = torch.stack([scene.ground_height[:, None].expand(n, m), s.uniform(*cfg.walker_height, n, m)], -1)
    c = scene.cylinders
    cylinders = Cylinders(
        torch.cat([c.center, anchor], 1),
        torch.cat([c.radius, s.uniform(*cfg.walker_radius, n, m)], 1),
        torch.cat([c.z_range, z_range], 1),
        torch.cat([c.mask, torch.ones(n, m, dtype=torch.bool, device=s.device)], 1),
    )
    moving = dataclasses.replace(scene, cylinders=cylinders, walkers=walkers)
    return moving.at_time(torch.zeros(n, device=s.device))


WALL_THICKNESS = 0.2


def _corridor_walls(n: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """The corridor's fixed structure: two side walls and a ceiling, slightly longer than the corridor (centres and
    half extents [n, 3, 3])."""
    length, half_w, height, half_t = CORRIDOR_LENGTH, CORRIDOR_WIDTH / 2, CORRIDOR_HEIGHT, WALL_THICKNESS / 2
    center = torch.tensor(
        [
            [length / 2, half_w + half_t, height / 2],
            [length / 2, -half_w - half_t, height / 2],
            [length / 2, 0.0, height + half_t],
        ],
        device=device,
    )
    half = torch.tensor(
        [
            [length / 2 + 4, half_t, height / 2 + 0.2],
            [length / 2 + 4, half_t, height / 2 + 0.2],
            [length / 2 + 4, half_w + 0.2, half_t],
        ],
        device=device,
    )
    return center.expand(n, 3, 3), half.expand(n, 3, 3)


def _side_walls(scene: Scene) -> tuple[Tensor, Tensor]:
    """Two walls filling the outer ``WALL_THICKNESS`` of the arena's lateral extent over its whole length and height
    (centres and half extents [n, 2, 3])."""
    low, high = scene.arena_low, scene.arena_high  # [n, 3]
    middle, half = (low + high) / 2, (high - low) / 2
    half_t = WALL_THICKNESS / 2
    centers, halves = [], []
    for y in (low[:, 1] + half_t, high[:, 1] - half_t):
        centers.append(torch.stack([middle[:, 0], y, middle[:, 2]], -1))
        halves.append(torch.stack([half[:, 0], torch.full_like(y, half_t), half[:, 2]], -1))
    return torch.stack(centers, 1), torch.stack(halves, 1)


def _with_walls(boxes: Boxes, center: Tensor, half_extent: Tensor, present: Tensor | None = None) -> Boxes:
    """``boxes`` followed by axis-aligned walls (``center``, ``half_extent``: [n, W, 3]), present in the scenes
    where ``present`` [n] holds (all when None)."""
    n, n_walls = center.shape[:2]
    eye = torch.eye(3, device=center.device).expand(n, n_walls, 3, 3)
    mask = torch.ones(n, n_walls, dtype=torch.bool, device=center.device)
    if present is not None:
        mask &= present[:, None]
    return Boxes(
        torch.cat([boxes.center, center], 1),
        torch.cat([boxes.half_extent, half_extent], 1),
        torch.cat([boxes.rotation, eye], 1),
        torch.cat([boxes.mask, mask], 1),
    )


class _Sampler:
    def __init__(self, generator: torch.Generator, device: torch.device) -> None:
        self.generator, self.device = generator, device

    def uniform(self, low: float | Tensor, high: float | Tensor, *shape: int) -> Tensor:
        return low + (high - low) * torch.rand(*shape, generator=self.generator, device=self.device)

    def zeros(self, *shape: int) -> Tensor:
        return torch.zeros(*shape, device=self.device)


def _empty_spheres(s: _Sampler, n: int) -> Spheres:
    return Spheres(s.zeros(n, 0, 3), s.zeros(n, 0), s.zeros(n, 0).bool())


def _endpoints(cfg: SceneConfig, s: _Sampler, n: int, start_x: float, target_x: float, lateral: float):
    heights = cfg.flight_height
    start = torch.stack([s.zeros(n) + start_x, s.uniform(-lateral, lateral, n), s.uniform(*heights, n)], -1)
    target = torch.stack([s.zeros(n) + target_x, s.uniform(-lateral, lateral, n), s.uniform(*heights, n)], -1)
    return start, target


def _arena(s: _Sampler, n: int, low: tuple[float, float, float], high: tuple[float, float, float]):
    return (
        torch.tensor(low, device=s.device).expand(n, 3).clone(),
        torch.tensor(high, device=s.device).expand(n, 3).clone(),
    )


def _cluttered(cfg: SceneConfig, n: int, s: _Sampler) -> Scene:
    n_sph = cfg.n_obstacles // 3
    n_box = (cfg.n_obstacles - n_sph) // 2
    n_cyl = cfg.n_obstacles - n_sph - n_box
    half_w = cfg.width / 2

    def xy(k: int) -> Tensor:
        return torch.stack([s.uniform(2.0, cfg.length - 2.0, n, k), s.uniform(-half_w, half_w, n, k)], -1)

    sph_xy = xy(n_sph)
    spheres = Spheres(
        torch.cat([sph_xy, s.uniform(0.5, 4.0, n, n_sph, 1)], -1), s.uniform(0.4, 1.2, n, n_sph), s.zeros(n, n_sph) == 0
    )
    box_height = s.uniform(2.0, 6.0, n, n_box)
    half = torch.stack([s.uniform(0.3, 0.8, n, n_box), s.uniform(0.3, 0.8, n, n_box), box_height / 2], -1)
    rotation = euler_to_matrix(
        s.uniform(-15 * DEG, 15 * DEG, n, n_box),
        s.uniform(-15 * DEG, 15 * DEG, n, n_box),
        s.uniform(-math.pi, math.pi, n, n_box),
    )
    boxes = Boxes(torch.cat([xy(n_box), (box_height / 2)[..., None]], -1), half, rotation, s.zeros(n, n_box) == 0)
    cyl_z = torch.stack([s.zeros(n, n_cyl), s.uniform(4.0, 8.0, n, n_cyl)], -1)
    cylinders = Cylinders(xy(n_cyl), s.uniform(0.2, 0.6, n, n_cyl), cyl_z, s.zeros(n, n_cyl) == 0)

    start, target = _endpoints(cfg, s, n, 0.0, cfg.length, min(2.0, half_w))
    # Remove obstacles that crowd the start or the target: the task must be feasible from the first step.
    for family in (spheres, boxes, cylinders):
        if family.count:
            near = torch.minimum(family.sdf(start[:, None]), family.sdf(target[:, None]))[:, 0]
            family.mask &= near > cfg.clearance
    half_arena = half_w + cfg.side_margin
    low, high = _arena(s, n, (-5.0, -half_arena, 0.0), (cfg.length + 5.0, half_arena, cfg.ceiling))
    return Scene(spheres, boxes, cylinders, s.zeros(n), start, target, low, high)


def forest_cells(cfg: SceneConfig) -> tuple[int, int, float]:
    """Number of cells along x and y and the cell side for the forest generator."""
    side = math.sqrt(cfg.sparsity)
    return max(1, int(cfg.length // side)), max(1, int(cfg.width // side)), side


def _forest(cfg: SceneConfig, n: int, s: _Sampler) -> Scene:
    nx, ny, side = forest_cells(cfg)
    k = nx * ny
    ix = torch.arange(nx, device=s.device).repeat_interleave(ny).float()
    iy = torch.arange(ny, device=s.device).repeat(nx).float()
    radius = s.uniform(cfg.tree_radius[0], cfg.tree_radius[1], n, k)
    margin = radius + 0.05  # a tree stays inside its own cell, so neighbours never overlap
    cell_x = ix * side + s.uniform(margin, side - margin, n, k)
    cell_y = (iy - ny / 2) * side + s.uniform(margin, side - margin, n, k)
    z = torch.stack([s.zeros(n, k), s.uniform(6.0, 10.0, n, k)], -1)
    cylinders = Cylinders(torch.stack([cell_x, cell_y], -1), radius, z, s.zeros(n, k) == 0)
    length, half_w = nx * side, ny * side / 2
    start, target = _endpoints(cfg, s, n, -3.0, length + 3.0, min(2.0, half_w))
    half_arena = half_w + cfg.side_margin
    low, high = _arena(s, n, (-8.0, -half_arena, 0.0), (length + 8.0, half_arena, cfg.ceiling))
    empty_boxes = Boxes(s.zeros(n, 0, 3), s.zeros(n, 0, 3), s.zeros(n, 0, 3, 3), s.zeros(n, 0).bool())
    return Scene(_empty_spheres(s, n), empty_boxes, cylinders, s.zeros(n), start, target, low, high)


def _corridor(cfg: SceneConfig, n: int, s: _Sampler) -> Scene:
    length, half_w, height = CORRIDOR_LENGTH, CORRIDOR_WIDTH / 2, CORRIDOR_HEIGHT
    n_slots = int((length - 8.0) / 2.5) + 1  # enough slots for the densest spacing
    gaps = s.uniform(2.5, 5.0, n, n_slots)
    along = 4.0 + torch.cumsum(gaps, -1) - gaps[:, :1]
    present = along < length - 4.0
    lateral = s.uniform(-half_w + 0.5, half_w - 0.5, n, n_slots)
    is_box = torch.rand(n, n_slots, generator=s.generator, device=s.device) < 0.5
    box_half = torch.stack(
        [s.uniform(0.2, 0.8, n, n_slots), s.uniform(0.2, 0.8, n, n_slots), s.zeros(n, n_slots) + height / 2], -1
    )
    box_rot = euler_to_matrix(s.zeros(n, n_slots), s.zeros(n, n_slots), s.uniform(-math.pi, math.pi, n, n_slots))
    box_center = torch.stack([along, lateral, s.zeros(n, n_slots) + height / 2], -1)

    boxes = Boxes(box_center, box_half, box_rot, present & is_box)
    cyl_z = torch.stack([s.zeros(n, n_slots), s.zeros(n, n_slots) + height], -1)
    cylinders = Cylinders(torch.stack([along, lateral], -1), s.uniform(0.2, 0.4, n, n_slots), cyl_z, present & ~is_box)
    start = torch.stack([s.zeros(n), s.zeros(n), s.zeros(n) + 1.5], -1)
    target = torch.stack([s.zeros(n) + length, s.zeros(n), s.zeros(n) + 1.5], -1)
    low, high = _arena(s, n, (-4.0, -half_w, 0.0), (length + 4.0, half_w, height))
    return Scene(_empty_spheres(s, n), boxes, cylinders, s.zeros(n), start, target, low, high)
