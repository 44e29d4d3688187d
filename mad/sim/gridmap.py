"""Robocentric occupancy (OGM) and visibility (VGM) grid maps (MAD paper section III-B.1).

The grid lives in the robocentric *local* frame of :mod:`mad.sim.frames`: origin at the drone position, axes of
``yaw_rotation(heading)`` (x forward, y left, z up; yaw only). Every rotation passed here as ``local_rotation`` /
``rotation`` is such a ``world_from_local`` yaw rotation; the kernels rely on it (vertical local z).

Voxel layout: the box ``x_range x y_range x z_range`` (metres, local frame) is cut into cubes of side
``voxel_size``; ``shape = (X, Y, Z)``. Voxel ``(ix, iy, iz)`` spans ``[low + i * voxel_size, low + (i + 1) *
voxel_size)`` on each axis (ix along local x, iy along local y, iz along z) and has the flat index
``(ix * Y + iy) * Z + iz`` (C order over ``[X, Y, Z]``); maps are ``[n, V]`` bool tensors in that order.

- :func:`occupancy`: a voxel is occupied when its centre lies inside an obstacle or at / below the ground
  (``Scene.contains``, closed solids). Every obstacle meets a vertical line in one interval (the primitives are
  convex), so the kernels compute per (obstacle, column) the interval of levels whose centres are inside; no
  per-voxel distance is evaluated. Obstacles are culled per tile of columns with their exact local bounding box.
- :func:`current_visibility`: every pixel gives the segment from the camera centre to its measured point; every
  voxel the segment passes through is marked, the end point's included (exact voxel traversal, Amanatides-Woo
  with crossing counts, see :func:`_ray_setup_core`).
- :func:`carry_visibility`: the previous VGM carried into the current frame through 8 anchors per voxel.
- :func:`update_visibility`: ``VGM_t = current OR carried``. The environment clears the VGM on reset (pass an
  all-false ``previous``, or ``previous & ~reset[:, None]``): a new episode starts with nothing seen.
- :func:`pack` / :func:`unpack`: 8 voxels per byte (500 bytes for the default 4000-voxel map).

Measure-zero ties (a point exactly on a voxel face, a segment through a voxel edge or corner, a segment end on a
face) are resolved by floating-point rounding and may go either way; nothing else is approximate.

Backends (``GridConfig.backend``): the torch kernels here are the reference and run on any device; on CPU,
``auto`` (the default) hands the scatter-heavy parts of the visibility map, the traversal walk and the carry-over,
to the numba kernels of :mod:`mad.sim.gridmap_cpu` (per-env loops, plain stores; 3-4x faster on 2 cores), which
consume the same torch-computed walk setup and relative pose and give identical maps.

The torch kernels are plain functions of tensors (fixed-size loops, no data-dependent Python control flow in the
hot code), so ``Grid(cfg, device, compile=True)`` wraps them with ``torch.compile`` (default ``dynamic=None``):
same results. What stays eager between the compiled pieces: the occupancy culling (``nonzero``) and row gathers, and
every index write (``index_put`` / ``index_add``): compiled scatters are slower than the eager ones on CPU.
Eager mode has its own in-place variant of the visibility walk (:func:`_walk_in_place`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from mad.config import ConfigError, check_bool, check_choice, check_interval, check_range
from mad.sim.camera import Camera
from mad.sim.scene import Scene

_TILE = 4  # occupancy culling tiles: 4 x 4 columns
_CHUNK = 9  # compiled visibility: walk steps per fused kernel
BACKENDS = ("auto", "torch", "numba")
HISTORIES = ("exact", "anchors")  # see mad.sim.visibility_history


@dataclass
class GridConfig:
    x_range: tuple[float, float] = (-3.0, 5.0)  # local x extent (m), forward
    y_range: tuple[float, float] = (-4.0, 4.0)  # local y extent (m), left
    z_range: tuple[float, float] = (-2.0, 2.0)  # local z extent (m), up
    voxel_size: float = 0.4  # cube side (m)
    free_on_no_return: bool = True  # pixels with no return mark free space up to the range limit
    backend: str = "auto"  # visibility kernels: "torch", "numba" (CPU) or "auto" (numba on CPU, torch elsewhere)
    history: str = "exact"  # visibility history: "exact" (seen segments) or "anchors" (the paper's per-step carry)
    history_cells: int = 3  # exact history: window cells per voxel side
    history_extent: float = 25.6  # exact history: window side in x and y (m, whole cells); 64 cells high

    def __post_init__(self) -> None:
        check_range("grid.voxel_size", self.voxel_size, 1e-3, 100.0)
        check_choice("grid.backend", self.backend, BACKENDS)
        check_choice("grid.history", self.history, HISTORIES)
        if not isinstance(self.history_cells, int) or not 1 <= self.history_cells <= 16:
            raise ConfigError(f"grid.history_cells must be an integer in [1, 16], got {self.history_cells!r}")
        check_bool("grid.free_on_no_return", self.free_on_no_return)
        for name in ("x_range", "y_range", "z_range"):
            extent = getattr(self, name)
            check_interval(f"grid.{name}", extent, -1e4, 1e4)
            cells = (extent[1] - extent[0]) / self.voxel_size
            if round(cells) < 1 or abs(cells - round(cells)) > 1e-6 * max(1.0, cells):
                raise ConfigError(
                    f"grid.{name}={tuple(extent)!r}: the extent {extent[1] - extent[0]:g} m must be a positive "
                    f"integer multiple of grid.voxel_size={self.voxel_size:g}"
                )
        if self.history == "exact":
            self._check_history_window()

    def _check_history_window(self) -> None:
        """The exact history's window must hold the local grid at any yaw, with a cell to spare on each side."""
        cell = self.voxel_size / self.history_cells
        reach = max(math.hypot(x, y) for x in self.x_range for y in self.y_range)
        least = 2 * reach + 3 * cell  # + 1 cell: the extent is rounded down to whole cells
        check_range("grid.history_extent", self.history_extent, least, 1e4)
        height = self.z_range[1] - self.z_range[0]
        if height + 2 * cell > 64 * cell + 1e-9:
            raise ConfigError(
                f"grid.z_range={tuple(self.z_range)!r}: the exact history's window is 64 cells high "
                f"({64 * cell:g} m at grid.history_cells={self.history_cells}); the grid's {height:g} m plus a cell "
                "on each side must fit: use fewer grid.history_cells (larger cells) or grid.history=anchors"
            )

    @property
    def shape(self) -> tuple[int, int, int]:
        ranges = (self.x_range, self.y_range, self.z_range)
        return tuple(round((high - low) / self.voxel_size) for low, high in ranges)  # type: ignore[return-value]


class Grid:
    """Geometry of the robocentric grid and its (optionally ``torch.compile``-d) kernels.

    Attributes: ``shape`` (X, Y, Z), ``n_voxels`` V, ``voxel_size``, ``low`` (3 floats: the local-frame corner of
    voxel (0, 0, 0)), ``axis_centers`` (three 1-D tensors of voxel-centre coordinates) and ``centers`` [V, 3]
    (local frame, flat-index order).
    """

    def __init__(
        self,
        cfg: GridConfig | None = None,
        device: torch.device | str = "cpu",
        compile: bool = False,
        sync_free: bool = False,
    ):
        self.cfg = cfg = cfg if cfg is not None else GridConfig()
        self.device = torch.device(device)
        # Fixed-shape kernels whose sizes never depend on the data (no host reads; for GPUs): occupancy over every
        # (env, obstacle, tile) instead of the culled ones, visibility walks of the static step bound.
        self.sync_free = sync_free
        self.shape = cfg.shape
        x, y, z = self.shape
        self.n_voxels = x * y * z
        self.voxel_size = float(cfg.voxel_size)
        self.low = (float(cfg.x_range[0]), float(cfg.y_range[0]), float(cfg.z_range[0]))
        self.axis_centers = tuple(
            lo + (torch.arange(count, device=self.device, dtype=torch.float32) + 0.5) * self.voxel_size
            for lo, count in zip(self.low, self.shape, strict=True)
        )
        cx, cy, cz = torch.meshgrid(*self.axis_centers, indexing="ij")
        self.centers = torch.stack([cx, cy, cz], -1).reshape(-1, 3)
        self.backend = _resolve_backend(cfg, self.device, sync_free)
        self.anchor_x, self.anchor_y = _anchor_axes(self.low, self.voxel_size, self.shape, self.device)
        self.compiled = compile
        wrap = torch.compile if compile else (lambda fn: fn)
        self._tiles = wrap(_tiles)
        self._sphere_fields = wrap(_sphere_fields)
        self._cylinder_fields = wrap(_cylinder_fields)
        self._box_fields = wrap(_box_fields)
        self._occupied = wrap(_occupied)
        self._ray_setup = wrap(_ray_setup)
        self._ray_setup_core = wrap(_ray_setup_core)
        self._walk_chunk = wrap(_walk_chunk)
        self._carry = wrap(_carry_counts)

    def flat_index(self, ix: Tensor, iy: Tensor, iz: Tensor) -> Tensor:
        """Flat voxel index ``(ix * Y + iy) * Z + iz``."""
        _, y, z = self.shape
        return (ix * y + iy) * z + iz

    def voxel_of(self, points: Tensor) -> tuple[Tensor, Tensor]:
        """(flat index, inside) of local-frame points [..., 3]; the index is -1 where the point is outside."""
        low = torch.tensor(self.low, device=points.device, dtype=points.dtype)
        size = torch.tensor(self.shape, device=points.device)
        cell = torch.floor((points - low) / self.voxel_size).long()
        inside = ((cell >= 0) & (cell < size)).all(-1)
        flat = self.flat_index(cell[..., 0], cell[..., 1], cell[..., 2])
        return torch.where(inside, flat, -1), inside

    def ray_steps(self, camera: Camera) -> int:
        """Static bound on the voxels a clipped pixel segment of ``camera`` can visit, minus one.

        A segment of length l (voxel units) crosses at most ``floor(|d_a|) + 1`` planes of axis a and
        ``sum |d_a| <= sqrt(3) l``; it also crosses at most ``X + Y + Z - 3`` planes inside the grid.
        """
        return walk_steps(camera.max_ray_length, self.voxel_size, self.shape)


def walk_steps(max_ray_length: float, voxel_size: float, shape) -> int:
    """:meth:`Grid.ray_steps` for segments up to ``max_ray_length`` (m) in a grid of cubes of ``voxel_size`` and
    ``shape`` (X, Y, Z)."""
    length = max_ray_length / voxel_size * (1 + 1e-5)
    return max(0, min(sum(shape) - 3, math.floor(math.sqrt(3.0) * length) + 3))


def _resolve_backend(cfg: GridConfig, device: torch.device, sync_free: bool = False) -> str:
    """The visibility backend for ``device``: numba kernels on CPU (``auto``), torch elsewhere or when the kernels
    must be sync-free."""
    if cfg.backend == "torch" or (cfg.backend == "auto" and (device.type != "cpu" or sync_free)):
        return "torch"
    from mad.sim.gridmap_cpu import MAX_LEVELS

    if device.type != "cpu":
        raise ConfigError(f"grid.backend=numba runs on CPU only, the device is {device}; use auto or torch")
    if cfg.history == "anchors" and cfg.shape[2] > MAX_LEVELS:
        if cfg.backend == "numba":
            raise ConfigError(
                f"grid.backend=numba with grid.history=anchors supports at most {MAX_LEVELS} levels, the grid has "
                f"{cfg.shape[2]}"
            )
        return "torch"
    return "numba"


# --------------------------------------------------------------------------------------------------- occupancy
@torch.no_grad()
def occupancy(grid: Grid, scene: Scene, position: Tensor, local_rotation: Tensor) -> Tensor:
    """OGM [n, V] bool: voxel centres (local frame of ``position`` [n, 3], ``local_rotation`` [n, 3, 3]) that lie
    inside an obstacle or at / below the ground (``Scene.contains``, closed solids).

    Each obstacle meets a vertical line in one interval (every primitive is convex), so per (obstacle, column)
    the kernels compute the interval of voxel levels whose centres lie inside and encode it as per-level counters
    (:func:`_level_fields`); ``index_add`` sums the counters of all obstacles per column and a level is occupied
    where its counter is non-zero. Obstacles are first culled per (env, obstacle, tile of 4 x 4 columns) with
    their exact local-frame bounding box, so the work scales with the columns an obstacle can reach.
    """
    n = position.shape[0]
    nx, ny, _ = grid.shape
    layout = _field_layout(scene.obstacle_mask.shape[1] + 1, grid.shape[2])  # + 1: the ground
    dump = n * nx * ny
    acc = torch.zeros(dump + 1, layout[2], dtype=torch.float64, device=position.device)
    geometry = (grid.low, grid.voxel_size, grid.shape)
    for family, bounds, fields in (
        (scene.spheres, _sphere_bounds, grid._sphere_fields),
        (scene.cylinders, _cylinder_bounds, grid._cylinder_fields),
        (scene.boxes, _box_bounds, grid._box_fields),
    ):
        if not family.count:
            continue
        overlap = grid._tiles(family, bounds, position, local_rotation, *geometry)  # [n, K, tiles x, tiles y]
        if grid.sync_free:  # every (env, entry, tile); the culled ones write to the dump row
            env, entry, tile_x, tile_y = _all_indices(overlap.shape, position.device)
        else:
            env, entry, tile_x, tile_y = overlap.nonzero().unbind(-1)
        if env.numel():
            rows = family.select(env, entry)
            position_rows, rotation_rows = position.index_select(0, env), local_rotation.index_select(0, env)
            dest, values = fields(rows, env, position_rows, rotation_rows, tile_x, tile_y, *geometry, dump, layout)
            if grid.sync_free:
                dest = torch.where(overlap.reshape(-1, 1, 1), dest, dump)
            acc.index_add_(0, dest.reshape(-1), values.reshape(-1, layout[2]))
    occupied = grid._occupied(acc[:-1], scene.ground_height, position, *geometry, layout)
    return occupied.view(n, grid.n_voxels)


def _all_indices(shape: torch.Size, device: torch.device) -> tuple[Tensor, ...]:
    """The index columns of every element of a tensor of ``shape``, in C order: ``nonzero`` of an all-true mask."""
    grids = torch.meshgrid(*(torch.arange(size, device=device) for size in shape), indexing="ij")
    return tuple(g.reshape(-1) for g in grids)


def _field_layout(max_count: int, nz: int) -> tuple[int, int, int]:
    """(bits per level counter, counters per word, words per column) for counts up to ``max_count``.

    Counters are whole bytes (8 or 16 bits) so that decoding is a byte view; a word holds 48 bits, so it stays an
    exact integer in float64 while the counters are built and summed."""
    if max_count >= 1 << 16:
        raise ValueError(f"at most {(1 << 16) - 1} overlapping solids per voxel are supported, got {max_count}")
    bits = 8 if max_count < 1 << 8 else 16
    per_word = 48 // bits
    return bits, per_word, -(-nz // per_word)


def _pow2(exponent: Tensor) -> Tensor:
    """Exact 2 ** exponent (float64) of integer-valued exponents in [0, 1023) via the IEEE exponent bits."""
    return ((exponent.to(torch.int64) + 1023) * (1 << 52)).view(torch.float64)


def _level_fields(lo: Tensor, hi: Tensor, nz: int, bits: int, per_word: int, words: int) -> Tensor:
    """Counters [..., words] (float64) holding a 1 for every level k in [0, nz) with ``lo <= k <= hi``.

    Level k is counter ``k % per_word`` (bits ``bits * (k % per_word)`` and up) of word ``k // per_word``; a run
    of ones from counter a to counter b - 1 is ``(2^(bits b) - 2^(bits a)) / (2^bits - 1)``, exact in float64.
    """
    k_lo = torch.ceil(lo.clamp(0.0, float(nz)))
    k_end = torch.floor((hi + 1.0).clamp(0.0, float(nz)))
    scale = 1.0 / float((1 << bits) - 1)
    out = []
    for word in range(words):
        a = (k_lo - word * per_word).clamp(0.0, float(per_word)) * bits
        b = (k_end - word * per_word).clamp(0.0, float(per_word)) * bits
        out.append((_pow2(b) - _pow2(a)).clamp_min(0.0) * scale)
    return torch.stack(out, -1)


def _nonzero_levels(counts: Tensor, nz: int, bits: int, per_word: int) -> Tensor:
    """[cells, nz] bool: the level counters of ``counts`` [cells, words] (float64 words) that are non-zero.

    The words become int64 and are read back as their bytes (little-endian: counter j of a word is its j-th
    8- or 16-bit chunk)."""
    cells, words = counts.shape
    chunks = counts.to(torch.int64).view(torch.uint8 if bits == 8 else torch.int16)  # [cells, words * 64 / bits]
    chunks = chunks.view(cells, words, 64 // bits)[..., :per_word].reshape(cells, words * per_word)
    return chunks[:, :nz] != 0


def _sphere_bounds(spheres, position: Tensor, rotation: Tensor) -> tuple[Tensor, Tensor]:
    centre = torch.einsum("nji,nkj->nki", rotation, spheres.center - position[:, None])  # local frame
    return centre, spheres.radius[..., None].expand_as(centre)


def _cylinder_bounds(cylinders, position: Tensor, rotation: Tensor) -> tuple[Tensor, Tensor]:
    z = cylinders.z_range - position[:, None, 2:3]
    offset = torch.cat([cylinders.center - position[:, None, :2], z.mean(-1, keepdim=True)], -1)
    centre = torch.einsum("nji,nkj->nki", rotation, offset)
    half_height = (z[..., 1] - z[..., 0]) / 2
    return centre, torch.stack([cylinders.radius, cylinders.radius, half_height], -1)


def _box_bounds(boxes, position: Tensor, rotation: Tensor) -> tuple[Tensor, Tensor]:
    centre = torch.einsum("nji,nkj->nki", rotation, boxes.center - position[:, None])
    local_from_box = torch.einsum("nji,nkjb->nkib", rotation, boxes.rotation)
    return centre, torch.einsum("nkib,nkb->nki", local_from_box.abs(), boxes.half_extent)  # exact AABB


def _tile_overlap(centre: Tensor, extent: Tensor, mask: Tensor, low, voxel_size: float, shape) -> Tensor:
    """[n, K, tiles_x, tiles_y]: the entry's local AABB (centre +- extent) reaches the voxel centres of the tile's
    columns (and the grid's levels); conservative by 1e-4 m."""
    nx, ny, nz = shape
    device, dtype = centre.device, centre.dtype
    margin = 1e-4

    def axis(count: int, lo: float, c: Tensor, e: Tensor) -> Tensor:
        first = torch.arange(0, count, _TILE, device=device, dtype=dtype)
        last = torch.clamp(first + (_TILE - 1), max=count - 1)
        centre_lo = lo + (first + 0.5) * voxel_size - margin
        centre_hi = lo + (last + 0.5) * voxel_size + margin
        return (c[..., None] - e[..., None] <= centre_hi) & (c[..., None] + e[..., None] >= centre_lo)

    in_x = axis(nx, low[0], centre[..., 0], extent[..., 0])
    in_y = axis(ny, low[1], centre[..., 1], extent[..., 1])
    z_lo = low[2] + 0.5 * voxel_size - margin
    z_hi = low[2] + (nz - 0.5) * voxel_size + margin
    in_z = (centre[..., 2] - extent[..., 2] <= z_hi) & (centre[..., 2] + extent[..., 2] >= z_lo) & mask
    return in_x[..., :, None] & in_y[..., None, :] & in_z[..., None, None]


def _tile_columns(env: Tensor, tile_x: Tensor, tile_y: Tensor, low, voxel_size: float, shape, dump: int):
    """Columns of each row's tile: local x [M, T] and y [M, T] of their centres, destinations [M, T, T]
    (``env * X * Y + ix * Y + iy``; ``dump`` for columns beyond the grid edge)."""
    nx, ny, _ = shape
    offset = torch.arange(_TILE, device=env.device)
    ix = tile_x[:, None] * _TILE + offset  # [M, T]
    iy = tile_y[:, None] * _TILE + offset
    xs = low[0] + (ix + 0.5) * voxel_size
    ys = low[1] + (iy + 0.5) * voxel_size
    inside = (ix < nx)[:, :, None] & (iy < ny)[:, None, :]
    dest = torch.where(inside, (env[:, None, None] * nx + ix[:, :, None]) * ny + iy[:, None, :], dump)
    return xs, ys, dest


def _sphere_fields(rows, env, position, rotation, tile_x, tile_y, low, voxel_size, shape, dump, layout):
    """(destinations [M, T, T], counters [M, T, T, words]) of single-sphere rows over their tile's columns."""
    xs, ys, dest = _tile_columns(env, tile_x, tile_y, low, voxel_size, shape, dump)
    centre = torch.einsum("mji,mj->mi", rotation, rows.center[:, 0] - position)  # local frame
    middle = ((centre[:, 2] - low[2]) / voxel_size - 0.5)[:, None, None]  # level units: level k's centre is k
    dx2 = ((xs - centre[:, 0:1]) / voxel_size) ** 2
    dy2 = ((ys - centre[:, 1:2]) / voxel_size) ** 2
    w2 = ((rows.radius / voxel_size) ** 2 - dx2)[:, :, None] - dy2[:, None, :]  # [M, T, T]
    w = torch.sqrt(w2.clamp_min(0.0))
    hi = torch.where(w2 >= 0, middle + w, -1.0)
    return dest, _level_fields(middle - w, hi, shape[2], *layout)


def _cylinder_fields(rows, env, position, rotation, tile_x, tile_y, low, voxel_size, shape, dump, layout):
    """Vertical capped cylinders (local z = world z - position z: the frames are yaw-only)."""
    xs, ys, dest = _tile_columns(env, tile_x, tile_y, low, voxel_size, shape, dump)
    offset = rows.center[:, 0] - position[:, :2]
    cx = offset[:, 0] * rotation[:, 0, 0] + offset[:, 1] * rotation[:, 1, 0]  # R^T (c - p), xy block
    cy = offset[:, 0] * rotation[:, 0, 1] + offset[:, 1] * rotation[:, 1, 1]
    dx2 = (xs - cx[:, None]) ** 2
    dy2 = (ys - cy[:, None]) ** 2
    inside = (rows.radius**2 - dx2)[:, :, None] - dy2[:, None, :] >= 0  # [M, T, T]
    z = (rows.z_range[:, 0] - position[:, 2:3] - low[2]) / voxel_size - 0.5  # [M, 2] level units
    span = _level_fields(z[:, 0], z[:, 1], shape[2], *layout)  # [M, words]
    return dest, torch.where(inside[..., None], span[:, None, None], 0.0)


def _box_fields(rows, env, position, rotation, tile_x, tile_y, low, voxel_size, shape, dump, layout):
    """Oriented boxes: box coordinates ``q = B^T (R c + p - centre) = M c + o`` are affine in the local point c,
    so each of the three slabs |q_a| <= h_a bounds the level of a column to an interval."""
    xs, ys, dest = _tile_columns(env, tile_x, tile_y, low, voxel_size, shape, dump)
    box = rows.rotation[:, 0]  # [M, 3, 3] world_from_box
    m = torch.einsum("mwa,mwb->mab", box, rotation)  # box_from_local
    o = torch.einsum("mwa,mw->ma", box, position - rows.center[:, 0])
    half = rows.half_extent[:, 0]
    z_centre0 = low[2] + 0.5 * voxel_size
    coeff = m[..., 2] * voxel_size  # q_a = coeff_a * level + base_a(x, y)
    coeff = torch.where(coeff.abs() < 1e-12, 1e-12, coeff)  # a vertical slab: bounds at +-1e12 or empty
    inv = 1.0 / coeff
    base0 = o + m[..., 2] * z_centre0  # [M, 3]
    # bounds (+-h - base) / coeff, separable in (x, y)
    first = ((-half - base0)[..., None] - m[..., 0, None] * xs[:, None, :]) * inv[..., None]  # [M, 3, T]
    other = first + (2 * half * inv)[..., None]
    positive = (inv > 0)[..., None]
    lo_x, hi_x = torch.where(positive, first, other), torch.where(positive, other, first)
    from_y = -(m[..., 1, None] * ys[:, None, :]) * inv[..., None]  # [M, 3, T]
    lo = (lo_x[..., :, None] + from_y[..., None, :]).amax(1)  # [M, T, T]
    hi = (hi_x[..., :, None] + from_y[..., None, :]).amin(1)
    return dest, _level_fields(lo, hi, shape[2], *layout)


def _occupied(acc: Tensor, ground_height: Tensor, position: Tensor, low, voxel_size, shape, layout) -> Tensor:
    """Occupied levels [n * X * Y, Z] from the summed counters [n * X * Y, words], plus the ground under each env
    (local z = world z - position z: the frames are yaw-only)."""
    nx, ny, nz = shape
    bits, per_word, words = layout
    n = position.shape[0]
    ground = (ground_height - position[:, 2] - low[2]) / voxel_size - 0.5  # level units
    fields = _level_fields(torch.full_like(ground, -1.0), ground, nz, *layout)  # [n, words]
    counts = acc.view(n, nx * ny, words) + fields[:, None]
    return _nonzero_levels(counts.view(n * nx * ny, words), nz, bits, per_word)


def _tiles(family, bounds, position: Tensor, rotation: Tensor, low, voxel_size: float, shape) -> Tensor:
    centre, extent = bounds(family, position, rotation)
    return _tile_overlap(centre, extent, family.mask, low, voxel_size, shape)


# ------------------------------------------------------------------------------------------ current visibility
@torch.no_grad()
def current_visibility(
    grid: Grid,
    depth: Tensor,
    camera: Camera,
    camera_origin: Tensor,
    camera_rotation: Tensor,
    position: Tensor,
    local_rotation: Tensor,
) -> Tensor:
    """Visibility of the current frame [n, V] bool: the voxels crossed by the pixel segments of ``depth``.

    ``depth`` [n, H, W] is the camera's z-depth image (use the one the policy sees), ``camera_origin`` [n, 3] and
    ``camera_rotation`` [n, 3, 3] (``world_from_camera``) its pose from ``Camera.pose``; ``position`` [n, 3] and
    ``local_rotation`` [n, 3, 3] define the grid frame. A pixel with ``depth >= max_range`` (no return) marks free
    space up to its max-range point when ``grid.cfg.free_on_no_return`` and nothing otherwise. Segments are
    clipped to the grid; every voxel they touch is marked, the one holding the end point included.
    """
    n = depth.shape[0]
    args = (
        depth.reshape(n, -1),
        camera.pixel_directions,
        camera_origin,
        camera_rotation,
        position,
        local_rotation,
        grid.low,
        grid.voxel_size,
        grid.shape,
        float(camera.cfg.max_range),
        grid.cfg.free_on_no_return,
        grid.ray_steps(camera),
    )
    steps = args[-1]
    if grid.backend == "numba":
        from mad.sim.gridmap_cpu import mark_segments

        index, total, constants = grid._ray_setup_core(*args)
        return mark_segments(index, total, constants, grid.shape)
    if not grid.compiled:
        return _mark(_ray_voxels(*args, trim=not grid.sync_free), n, grid.shape, steps)
    # compiled: the setup, then the walk in chunks of _CHUNK steps (one fused kernel each, state in registers);
    # the index writes stay eager (compiled stores of scattered bytes from two threads are much slower)
    chunks = -(-steps // _CHUNK)
    steps = chunks * _CHUNK  # the padding steps only produce unused slots
    state, total, constants, slots = grid._ray_setup(*args[:-1], steps)
    beyond = float(_slot_layout(n, grid.shape, steps)[0])
    marks = _marks(n, grid.shape, steps, depth.device)
    marks[slots.reshape(-1)] = True
    for chunk in range(chunks):
        step0 = torch.full((), float(chunk * _CHUNK), device=depth.device)
        state, slots = grid._walk_chunk(state, total, constants, step0, _CHUNK, beyond)
        marks[slots.reshape(-1)] = True
    return marks[: n * grid.n_voxels].view(n, grid.n_voxels)


def _slot_layout(n: int, shape, steps: int) -> tuple[int, int]:
    """(offset of the unused slots, scratch size): a walk that ran past its end drifts by at most one column
    stride per step, so ``index + offset`` lands in ``[n * V, size)`` for every unused slot."""
    margin = (steps + 1) * shape[1] * shape[2] + 1
    dump = n * math.prod(shape)
    return dump + margin, 2 * (dump + margin)


def _marks(n: int, shape, steps: int, device) -> Tensor:
    """All-false marks over every env's voxels and the scratch tail of the unused slots."""
    return torch.zeros(_slot_layout(n, shape, steps)[1], dtype=torch.bool, device=device)


def _mark(voxels: Tensor, n: int, shape, steps: int) -> Tensor:
    """[n, V] bool with True at the flat indices ``voxels`` [steps', n, P]; unused slots (indices from n * V up to
    the scratch size of :func:`_slot_layout`) land in a scratch tail that is dropped."""
    dump = n * math.prod(shape)
    marks = _marks(n, shape, steps, voxels.device)
    marks[voxels.reshape(-1)] = True  # index_put_: same-value writes, parallel on CPU
    return marks[:dump].view(n, dump // n)


def _ray_setup_core(
    depth: Tensor,
    directions: Tensor,
    camera_origin: Tensor,
    camera_rotation: Tensor,
    position: Tensor,
    local_rotation: Tensor,
    low,
    voxel_size: float,
    shape,
    max_range: float,
    free_on_no_return: bool,
    steps: int,
):
    """Per-ray walk setup: (first flat index [n, P], walk length ``total`` [n, P], constants).

    Exact traversal (Amanatides & Woo) in voxel units ``u = (p_local - low) / voxel_size``, with the segment
    ``u(t) = s + t D``, t in [0, 1]:

    1. clip to the grid box: ``[t0, t1]`` by the slab method;
    2. first and last voxels ``i0 = floor(u(t0))``, ``i1 = floor(u(t1))``, clamped into the grid (clipped ends
       lie on its faces); the segment crosses exactly ``|i1_a - i0_a|`` planes of axis a in between, so the walk
       has exactly ``total = sum_a |i1_a - i0_a|`` steps and ends in ``i1`` whatever the rounding;
    3. (the walk) the k-th plane ahead along axis a is crossed at ``first_a + k / |D_a|`` (recomputed from the
       count k, no accumulated drift); each step moves one voxel along the axis whose next crossing comes first
       (ties: x, then y, then z). Crossings beyond ``i1`` come after ``t1`` and are never reached within the walk
       length, except when they coincide with the segment's last crossings to rounding: a segment end on a voxel
       edge (measure zero, like every tie here).

    Everything is elementwise on [n, P] tensors (per-axis structure of arrays, 0 / 1 float masks instead of
    booleans and ``where``). An axis the segment does not move along (``|D_a| < 1e-20``) gets ``D_a = 1e-20``:
    its crossings come at t ~ 1e20, i.e. never, and every division stays finite. Indices are exact integers in
    float32 (float64 for huge batches) until the int64 slots. ``steps`` is the static walk-length bound.
    """
    n = depth.shape[0]
    nx, ny, nz = shape
    sizes, strides = (nx, ny, nz), (ny * nz, nz, 1)
    scratch = _slot_layout(n, shape, steps)[1]
    index_type = depth.dtype if scratch < 2**24 else torch.float64  # exact integers up to the scratch size
    depth = torch.nan_to_num(depth, nan=-1.0)  # NaN or negative: an invalid pixel, marks nothing
    valid = _mask(torch.ge, depth, 0.0)
    if not free_on_no_return:
        valid = valid * _mask(torch.lt, depth, max_range)
    length = depth.clamp(0.0, max_range) * (1.0 / voxel_size)
    local_from_camera = torch.einsum("nji,njk->nik", local_rotation, camera_rotation)
    start = torch.einsum("nji,nj->ni", local_rotation, camera_origin - position)
    pixel = [c.contiguous() for c in directions.unbind(-1)]  # [P] camera-frame components
    axes = []
    for a in range(3):
        m = local_from_camera[:, a]  # [n, 3]: row a of local_from_camera
        d = (m[:, 0:1] * pixel[0] + m[:, 1:2] * pixel[1] + m[:, 2:3] * pixel[2]) * length  # [n, P] voxel units
        d = torch.addcmul(d, _mask(torch.lt, d.abs(), 1e-20), 1e-20 - d)  # no (near-)zero components
        inv = 1.0 / d
        s_a = ((start[:, a] - low[a]) / voxel_size)[:, None]  # [n, 1]
        t_low, t_high = -s_a * inv, (sizes[a] - s_a) * inv
        axes.append((d, inv, s_a, torch.minimum(t_low, t_high), torch.maximum(t_low, t_high)))
    t0 = torch.maximum(torch.maximum(axes[0][3], axes[1][3]), axes[2][3]).clamp_min(0.0)
    t1 = torch.minimum(torch.minimum(axes[0][4], axes[1][4]), axes[2][4]).clamp_max(1.0)
    hit = valid * _mask(torch.le, t0, t1)
    t0, t1 = t0.clamp_max(1.0), t1.clamp_min(0.0)  # unchanged where hit; finite elsewhere
    first, gap, step_along, total, index = [], [], [], None, None
    for a, (d, inv, s_a, _, _) in enumerate(axes):
        i0 = torch.floor(torch.addcmul(s_a, t0, d)).clamp(0.0, sizes[a] - 1.0)
        i1 = torch.floor(torch.addcmul(s_a, t1, d)).clamp(0.0, sizes[a] - 1.0)
        forward = _mask(torch.gt, d, 0.0)
        first.append((i0 + forward - s_a) * inv)  # time of the first plane ahead
        gap.append(inv.abs())
        step_along.append(((2.0 * strides[a]) * forward - strides[a]).to(index_type))  # +- stride
        count = (i1 - i0).abs()
        total = count if total is None else total + count
        index = i0 * strides[a] if index is None else index + i0 * strides[a]
    total = hit * (total + 1.0) - 1.0  # steps after the first voxel; -1: nothing to mark
    env = torch.arange(n, device=depth.device, dtype=index_type)[:, None] * (nx * ny * nz)
    index = env + index.to(index_type)  # [n, P]
    stride_z = step_along[2]
    constants = (*first, *gap, stride_z, step_along[0] - stride_z, step_along[1] - stride_z)
    return index, total, constants


def _ray_voxels(*args, trim: bool = False) -> Tensor:
    """Global flat voxel indices ``env * V + voxel`` [1 + steps', n, P] (int64) visited by each pixel segment,
    in walk order (the arguments of :func:`_ray_setup`); unused slots hold indices in ``[n * V, scratch size)``
    (see :func:`_slot_layout`). With ``trim`` (eager only) the walk stops at the longest walk of the batch (a host
    read of that length)."""
    steps = args[-1]
    index, total, constants = _ray_setup_core(*args)
    if trim:
        steps = min(steps, int(total.max().clamp_min(0.0)))
    return _walk_in_place(index, total, constants, steps, float(_slot_layout(index.shape[0], args[8], args[-1])[0]))


def _ray_setup(*args):
    """Compiled entry: (walk state, total, constants, slots of step 0 [1, n, P])."""
    index, total, constants = _ray_setup_core(*args)
    beyond = float(_slot_layout(index.shape[0], args[8], args[-1])[0])
    state = (*constants[:3], torch.zeros_like(total), torch.zeros_like(total), index)  # t_x, t_y, t_z, k_x, k_y
    return state, total, constants, (index + (total <= -1.0).to(index.dtype) * beyond).long()[None]


def _walk_chunk(state, total, constants, step0: Tensor, chunk: int, beyond: float):
    """``chunk`` steps of the traversal loop as plain functional tensor code (for torch.compile: one fused
    elementwise kernel): (new state, slots [chunk, n, P] int64) for steps ``step0 + 1 .. step0 + chunk``."""
    first_x, first_y, first_z, gap_x, gap_y, gap_z, stride_z, delta_x, delta_y = constants
    t_x, t_y, t_z, k_x, k_y, index = state
    out = []
    for j in range(1, chunk + 1):
        step = step0 + j
        x_before_y, y_before_z = (t_x <= t_y).to(t_x.dtype), (t_y <= t_z).to(t_x.dtype)
        x_first = x_before_y * (t_x <= t_z).to(t_x.dtype)
        y_first = y_before_z - y_before_z * x_before_y  # (1 - [x <= y]) [y <= z]
        index = index + stride_z + x_first * delta_x + y_first * delta_y
        k_x = k_x + x_first
        k_y = k_y + y_first
        t_x = first_x + k_x * gap_x
        t_y = first_y + k_y * gap_y
        t_z = first_z + (step - k_x - k_y) * gap_z
        out.append(index + (total <= step - 1.0).to(index.dtype) * beyond)  # beyond the walk: >= n * V
    return (t_x, t_y, t_z, k_x, k_y, index), torch.stack(out, 0).long()


def _walk_in_place(index, total, constants, steps: int, beyond: float) -> Tensor:
    """The loop of :func:`_walk_chunk` for eager mode, all steps into one [1 + steps, n, P] int64 tensor:
    preallocated buffers, in-place and ``out=`` ops only (fresh large tensors cost page faults on CPU),
    comparisons written straight into float buffers."""
    first_x, first_y, first_z, gap_x, gap_y, gap_z, stride_z, delta_x, delta_y = constants
    first = (first_x, first_y, first_z)
    t_x, t_y, t_z = (f.clone() for f in first)
    k_x, k_y, k_z = (torch.zeros_like(t_x) for _ in range(3))
    x_before_y, y_before_z, x_before_z, x_first, y_first = (torch.empty_like(t_x) for _ in range(5))
    index = index.clone()
    slot = torch.empty_like(index)
    out = torch.empty(steps + 1, *index.shape, dtype=torch.int64, device=index.device)
    for step in range(steps + 1):
        if step:
            torch.le(t_x, t_y, out=x_before_y)
            torch.le(t_y, t_z, out=y_before_z)
            torch.le(t_x, t_z, out=x_before_z)
            torch.mul(x_before_y, x_before_z, out=x_first)
            torch.addcmul(y_before_z, y_before_z, x_before_y, value=-1.0, out=y_first)
            index.add_(stride_z).addcmul_(x_first, delta_x).addcmul_(y_first, delta_y)
            k_x.add_(x_first)
            k_y.add_(y_first)
            k_z.add_(1.0).sub_(x_first).sub_(y_first)
            torch.addcmul(first_x, k_x, gap_x, out=t_x)
            torch.addcmul(first_y, k_y, gap_y, out=t_y)
            torch.addcmul(first_z, k_z, gap_z, out=t_z)
        torch.le(total, step - 1.0, out=slot)
        torch.add(index, slot, alpha=beyond, out=slot)
        out[step].copy_(slot)
    return out


def _mask(compare, a: Tensor, b) -> Tensor:
    """``compare(a, b)`` as 0. / 1. in a's dtype. Eager mode writes the comparison straight into a float tensor
    (several times faster on CPU than a bool result and a conversion); compiled code fuses either way."""
    if torch.compiler.is_compiling():
        return compare(a, b).to(a.dtype)
    return compare(a, b, out=torch.empty_like(a))


# ------------------------------------------------------------------------------------------------ carry-over
@torch.no_grad()
def carry_visibility(
    grid: Grid,
    previous: Tensor,
    previous_position: Tensor,
    previous_rotation: Tensor,
    position: Tensor,
    rotation: Tensor,
) -> Tensor:
    """The previous VGM [n, V] carried into the current local frame [n, V] bool.

    Each previously visible voxel contributes 8 anchors (its centre +- voxel_size / 4 on each axis, previous
    local frame), moved previous local -> world -> current local; a current voxel is visible when an anchor falls
    inside it (half-open voxels, floor), anchors that leave the grid are forgotten. Identity motion returns
    ``previous`` exactly (anchors sit a quarter voxel away from every face).

    Both frames are yaw-only, so the motion is a planar rigid motion plus a vertical shift: the two z anchors of
    level iz land at levels ``iz + s`` for two shifts s common to the whole env, and each of the 4 (x, y) anchors
    of a column lands in one column, the same for every level. So the kernel shifts each column's levels by the
    two shifts and adds them (per-level anchor counts, uint8), and ``index_add`` sums those rows into the
    destination column of each (x, y) anchor; a level is visible where its count is non-zero (at most 2 x 9
    anchors land in a cell, so uint8 never overflows).
    """
    if grid.backend == "numba":
        from mad.sim.gridmap_cpu import carry_columns

        frame = _carry_frame(previous_position, previous_rotation, position, rotation, grid.low, grid.voxel_size)
        return carry_columns(previous, *frame, grid.anchor_x, grid.anchor_y, grid.shape)
    counts, dest = grid._carry(
        previous, previous_position, previous_rotation, position, rotation, grid.low, grid.voxel_size, grid.shape
    )
    n = previous.shape[0]
    nx, ny, nz = grid.shape
    words = counts.view(torch.int64)  # 8 byte counters per word: sums never carry (counts <= 18)
    acc = torch.zeros(n * nx * ny + 1, words.shape[1], dtype=torch.int64, device=counts.device)
    for anchor in range(4):
        acc.index_add_(0, dest[anchor], words)
    return (acc[:-1].view(torch.uint8)[:, :nz] != 0).view(n, grid.n_voxels)


def _carry_frame(
    previous_position: Tensor, previous_rotation: Tensor, position: Tensor, rotation: Tensor, low, voxel_size: float
) -> tuple[Tensor, Tensor, Tensor]:
    """The previous local frame seen from the current grid, in voxel units: (``planar`` [n, 2, 2], the x-y block
    of ``current_from_previous`` / voxel_size; ``offset`` [n, 2], the previous origin's current-frame x, y minus
    the grid corner; ``move`` [n], its vertical shift). A previous-frame point (x, y, z) lands at the voxel
    coordinates ``planar @ (x, y) + offset`` and ``(z - z_low) / voxel_size + move``."""
    current_from_previous = torch.einsum("nji,njk->nik", rotation, previous_rotation)
    shift = torch.einsum("nji,nj->ni", rotation, previous_position - position)  # previous origin, current frame
    corner = torch.tensor(low[:2], device=position.device, dtype=position.dtype)
    return current_from_previous[:, :2, :2] / voxel_size, (shift[:, :2] - corner) / voxel_size, shift[:, 2] / voxel_size


def _anchor_axes(low, voxel_size: float, shape, device, dtype=torch.float32) -> tuple[Tensor, Tensor]:
    """Local x [X, 2] and y [Y, 2] of the anchors of each voxel row / column: centre -+ voxel_size / 4."""
    quarters = torch.tensor([-0.25, 0.25], device=device, dtype=dtype)
    return tuple(
        low[a] + (torch.arange(shape[a], device=device, dtype=dtype)[:, None] + 0.5 + quarters) * voxel_size
        for a in range(2)
    )


def _carry_counts(
    previous: Tensor,
    previous_position: Tensor,
    previous_rotation: Tensor,
    position: Tensor,
    rotation: Tensor,
    low,
    voxel_size: float,
    shape,
) -> tuple[Tensor, Tensor]:
    """(per-level anchor counts of each previous column after the vertical shift [n * X * Y, Z'] uint8, zero
    padded to Z' = a multiple of 8 levels; destination column ``env * X * Y + ix * Y + iy`` of each of its 4
    (x, y) anchors, or the dump ``n * X * Y``, [4, n * X * Y] int64)."""
    nx, ny, nz = shape
    n = previous.shape[0]
    device, dtype = position.device, position.dtype
    planar, offset, move = _carry_frame(previous_position, previous_rotation, position, rotation, low, voxel_size)
    # z: the anchors of level iz sit at iz + 0.5 -+ 0.25 (voxel units) and land at levels iz + floor(0.25 + move)
    # and iz + floor(0.75 + move): counts = column @ W with W[iz, z'] = [z' = iz + s_1] + [z' = iz + s_2]
    padded = -(-nz // 8) * 8
    levels = torch.arange(nz, device=device, dtype=dtype)
    targets = torch.arange(padded, device=device, dtype=dtype)
    weight = None
    for quarter in (0.25, 0.75):
        lands = levels[None, :, None] + torch.floor(quarter + move)[:, None, None] == targets  # [n, Z, Z']
        part = (lands & (targets < nz)).to(dtype)
        weight = part if weight is None else weight + part
    counts = torch.bmm(previous.view(n, nx * ny, nz).to(dtype), weight).to(torch.uint8)  # [n, X * Y, Z'], exact
    # x, y: the 4 anchors of each column moved by the planar rigid motion (voxel units)
    anchor_x, anchor_y = _anchor_axes(low, voxel_size, shape, device, dtype)
    r = planar[..., None, None]  # [n, 2, 2, 1, 1]
    from_x = (r[:, :, 0] * anchor_x + offset[..., None, None]).permute(0, 1, 3, 2)  # [n, 2 (new axis), 2, X]
    from_y = (r[:, :, 1] * anchor_y).permute(0, 1, 3, 2)  # [n, 2, 2 (y anchor), Y]
    cell = torch.floor(from_x[:, :, :, None, :, None] + from_y[:, :, None, :, None, :])  # [n, 2, 2, 2, X, Y]
    cell_x, cell_y = cell.unbind(1)
    ok = (cell_x >= 0) & (cell_x < nx) & (cell_y >= 0) & (cell_y < ny)  # [n, 2, 2, X, Y]
    env = torch.arange(n, device=device, dtype=dtype).reshape(n, 1, 1, 1, 1) * (nx * ny)
    dest = torch.where(ok, env + cell_x * ny + cell_y, n * nx * ny).long()
    return counts.reshape(n * nx * ny, padded), dest.permute(1, 2, 0, 3, 4).reshape(4, n * nx * ny)


@torch.no_grad()
def update_visibility(
    grid: Grid,
    previous: Tensor,
    previous_position: Tensor,
    previous_rotation: Tensor,
    depth: Tensor,
    camera: Camera,
    camera_origin: Tensor,
    camera_rotation: Tensor,
    position: Tensor,
    rotation: Tensor,
) -> Tensor:
    """``VGM_t = current_visibility(depth) OR carry_visibility(VGM_{t-1})`` [n, V] bool.

    The environment clears the VGM on reset: pass ``previous`` all false for envs that start a new episode.
    """
    current = current_visibility(grid, depth, camera, camera_origin, camera_rotation, position, rotation)
    return current | carry_visibility(grid, previous, previous_position, previous_rotation, position, rotation)


# ---------------------------------------------------------------------------------------------------- packing
def pack(mask: Tensor) -> Tensor:
    """Bit-pack boolean maps [n, V] into bytes [n, ceil(V / 8)] (uint8).

    Bit order: voxel ``v`` is bit ``v % 8`` (value ``1 << (v % 8)``, least significant first) of byte ``v // 8``,
    i.e. ``numpy.packbits(..., bitorder="little")``; the padding bits of the last byte are zero.
    """
    n, v = mask.shape
    padded = torch.nn.functional.pad(mask.to(torch.uint8), (0, -v % 8)).view(n, -1, 8)
    weights = torch.tensor([1 << i for i in range(8)], dtype=torch.uint8, device=mask.device)
    return (padded * weights).sum(-1, dtype=torch.uint8)


def unpack(packed: Tensor, n_voxels: int) -> Tensor:
    """Inverse of :func:`pack`: bytes [n, ceil(V / 8)] -> bool [n, V]."""
    bits = torch.arange(8, dtype=torch.uint8, device=packed.device)
    return ((packed[..., None] >> bits) & 1).bool().flatten(1)[:, :n_voxels]
