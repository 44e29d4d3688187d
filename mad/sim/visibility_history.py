"""Visibility history: what the camera has seen so far in each env's episode, viewed in the current local grid.

Two rules (``GridConfig.history``):

- ``exact`` (default): a voxel of the current grid is visible when a pixel segment observed earlier in the
  episode (or now) passes through the region of space the voxel covers *now*. The segments are kept, as the fine
  cells they cross, in a world-aligned *window* around the drone: ``history_cells`` cells per voxel side
  (0.1 m by default), ``history_extent`` metres wide in x and y, 64 cells high (one int64 word of level bits per
  window column). The window is placed on the drone at the first observation of an episode and moved by whole
  cells only (bits shift, nothing is resampled) when the local grid would leave it; space that leaves the window
  is forgotten (with the defaults, only space more than 12.8 m away horizontally or 3.2 m vertically, so only a
  flight that comes back notices). The view marks a voxel when one of the marked cells overlaps it (exact
  rotated-square / square and interval tests, strict). So, beyond measure-zero ties: every voxel that an
  observed segment inside the window passes through is marked, and a voxel is marked in addition only if an
  observed segment passes within one cell diagonal (``sqrt(3)`` cells, 0.17 m) of it. The map is a function of
  the stored segments and the current pose only: hovering keeps it unchanged, and a flight that sees nothing new
  moves it with the drone without growth. Segments end ``END_SHORTENING`` short of their measured point (at most
  1e-4 m): the window's cell faces lie on world multiples of the cell, the flat ground at z = 0 among them, and a
  hit on the ground would otherwise mark the cell below it by rounding, and with it voxels wholly underground.
- ``anchors``: the paper's rule, ``VGM_t = current OR carry(VGM_{t-1})`` with the 8-anchor carry-over of
  :func:`mad.sim.gridmap.carry_visibility`, applied every step. Each carry can move a voxel into a neighbour when
  the step moves it by a fraction of a voxel, so the map grows with motion that observed nothing.

Both are objects with the same calls: ``reset(ids)`` when envs start new episodes (nothing seen),
``update(depth, camera, camera_origin, camera_rotation, position, rotation, ids=None)``, which adds the frame's
segments and returns the visibility map [k, V] bool of the envs ``ids`` (all when None) in the local frame of
``position`` / ``rotation`` (``world_from_local`` yaw rotations, as everywhere in :mod:`mad.sim.gridmap`), and
``restart(ids, ...)`` for a step at which envs start new episodes (:func:`restart_update`; :func:`restart_where`
in fixed shapes).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from mad.sim.camera import Camera
from mad.sim.gridmap import Grid, _ray_voxels, carry_visibility, current_visibility, walk_steps

LEVELS = 64  # window cells per column: the bits of one int64 word
END_SHORTENING = 2e-5  # relative: segments stop this short of the measured point (1e-4 m at 5 m), see the docstring


class AnchorHistory:
    """The paper's per-step rule: the previous map carried by 8 anchors per voxel, OR the current frame."""

    def __init__(self, grid: Grid, n_envs: int):
        self.grid = grid
        device = grid.device
        self.map = torch.zeros(n_envs, grid.n_voxels, dtype=torch.bool, device=device)  # [n, V]
        self.position = torch.zeros(n_envs, 3, device=device)
        self.rotation = torch.eye(3, device=device).expand(n_envs, 3, 3).clone()

    @property
    def state(self) -> tuple[Tensor, ...]:
        """The per-env state tensors (leading dimension: the env), updated in place."""
        return self.map, self.position, self.rotation

    def reset(self, ids: Tensor) -> None:
        self.map[ids] = False

    def restart(self, restart: Tensor, *frame) -> Tensor:
        return restart_update(self, restart, *frame)

    @torch.no_grad()
    def update(self, depth, camera, camera_origin, camera_rotation, position, rotation, ids=None) -> Tensor:
        previous = _rows(ids, self.map, self.position, self.rotation)
        current = current_visibility(self.grid, depth, camera, camera_origin, camera_rotation, position, rotation)
        visible = current | carry_visibility(self.grid, *previous, position, rotation)
        _store(ids, (self.map, self.position, self.rotation), (visible, position, rotation))
        return visible


class ExactHistory:
    """The observed segments in a world-aligned window of fine cells (see the module docstring)."""

    def __init__(self, grid: Grid, n_envs: int):
        cfg = grid.cfg
        self.grid = grid
        self.cell = grid.voxel_size / cfg.history_cells  # window cell side (m)
        self.width = math.floor(cfg.history_extent / self.cell + 1e-6)  # window columns per horizontal axis
        corners = [(x, y) for x in cfg.x_range for y in cfg.y_range]
        self.reach = max(math.hypot(x, y) for x, y in corners)  # horizontal radius of the local grid (m)
        self.span = candidates(grid, self.cell)
        device = grid.device
        self.words = torch.zeros(n_envs, self.width, self.width, dtype=torch.int64, device=device)  # level bits
        self.origin = torch.zeros(n_envs, 3, dtype=torch.int64, device=device)  # window corner, in cells
        self.placed = torch.zeros(n_envs, dtype=torch.bool, device=device)  # the window holds this episode

    @property
    def state(self) -> tuple[Tensor, ...]:
        """The per-env state tensors (leading dimension: the env), updated in place."""
        return self.words, self.origin, self.placed

    def reset(self, ids: Tensor) -> None:
        self.words[ids] = 0
        self.placed[ids] = False

    def window(self, ids: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """World boxes (low [k, 3], high [k, 3], metres) of the windows: what the history can remember."""
        origin = self.origin if ids is None else self.origin[ids]
        low = origin.double() * self.cell
        size = torch.tensor([self.width, self.width, LEVELS], dtype=torch.float64, device=low.device)
        return low, low + size * self.cell

    @torch.no_grad()
    def restart(self, restart: Tensor, depth, camera, camera_origin, camera_rotation, position, rotation) -> Tensor:
        """:func:`restart_update` in one kernel call on the numba backend: the new episodes' rows mark fresh
        words, which replace the envs' words after the envs' own rows are done."""
        if self.grid.backend != "numba":
            return restart_update(self, restart, depth, camera, camera_origin, camera_rotation, position, rotation)
        from mad.sim.gridmap_cpu import history_update

        n = self.words.shape[0]
        fresh = torch.zeros(restart.numel(), self.width, self.width, dtype=torch.int64, device=self.words.device)
        placed = torch.cat([self.placed, torch.zeros_like(restart, dtype=torch.bool)])
        origin = torch.cat([self.origin, torch.zeros(restart.numel(), 3, dtype=torch.int64, device=restart.device)])
        _, origin = self._follow(self.words, origin, placed, position)  # moves only placed windows: rows < n
        walk, shape = self._walk_setup(origin, depth, camera, camera_origin, camera_rotation)
        pose = _view_pose(self.cell, origin, position, rotation)
        visible = history_update(
            self.words, walk, shape, pose, self._view_constants(), self.grid.shape, self.span, fresh
        )
        self.words[restart] = fresh
        self.origin.copy_(origin[:n])
        self.origin[restart] = origin[n:]
        self.placed[:] = True
        return visible.reshape(depth.shape[0], self.grid.n_voxels)

    @torch.no_grad()
    def update(self, depth, camera, camera_origin, camera_rotation, position, rotation, ids=None) -> Tensor:
        words, origin, placed = _rows(ids, self.words, self.origin, self.placed)
        words, origin = self._follow(words, origin, placed, position)
        walk, shape = self._walk_setup(origin, depth, camera, camera_origin, camera_rotation)
        pose = _view_pose(self.cell, origin, position, rotation)
        if self.grid.backend == "numba":
            from mad.sim.gridmap_cpu import history_update

            visible = history_update(words, walk, shape, pose, self._view_constants(), self.grid.shape, self.span)
        else:
            _or_cells_torch(words, _ray_voxels(*walk, trim=not self.grid.sync_free))
            visible = _view_torch(words, *_view_geometry(self.grid, self.cell, pose), self.span)
        _store(ids, (self.words, self.origin, self.placed), (words, origin, torch.ones_like(placed)))
        return visible.reshape(words.shape[0], self.grid.n_voxels)

    def _view_constants(self) -> tuple[float, ...]:
        """The grid's geometry for the numba view kernel: (low x, y, z, voxel side, window cell side) in metres."""
        return (*self.grid.low, self.grid.voxel_size, self.cell)

    def _follow(self, words: Tensor, origin: Tensor, placed: Tensor, position: Tensor) -> tuple[Tensor, Tensor]:
        """Place the windows of new episodes on the drone, and move (by whole cells) those the local grid would
        leave; moved windows keep the bits of the cells they still cover (``words`` changes in place)."""
        cfg, cell = self.grid.cfg, self.cell
        p = position.double()
        low = origin.double() * cell
        z_low, z_high = p[:, 2] + cfg.z_range[0], p[:, 2] + cfg.z_range[1]
        inside = (
            (p[:, :2] - self.reach >= low[:, :2]).all(-1)
            & (p[:, :2] + self.reach <= low[:, :2] + self.width * cell).all(-1)
            & (z_low >= low[:, 2])
            & (z_high <= low[:, 2] + LEVELS * cell)
        )
        move = ~(placed & inside)
        if not self.grid.sync_free and not move.any():
            return words, origin
        centred = torch.cat(
            [
                torch.floor(p[:, :2] / cell) - self.width // 2,
                torch.floor((z_low + z_high) / (2 * cell))[:, None] - LEVELS // 2,
            ],
            -1,
        ).long()
        if self.grid.sync_free:  # every window shifted (by zero where it stays), no host reads
            words.copy_(torch.where((move & placed)[:, None, None], _shifted_all(words, centred - origin), words))
        else:
            for env in (move & placed).nonzero()[:, 0].tolist():  # (new episodes' words are empty already)
                words[env] = _shifted(words[env], (centred[env] - origin[env]).tolist())
        return words, torch.where(move[:, None], centred, origin)

    def _walk_setup(self, origin: Tensor, depth, camera: Camera, camera_origin, camera_rotation):
        """Arguments of the walk over the window's cells (``gridmap._ray_setup_core`` / ``_ray_voxels``) of the
        frame's pixel segments, clipped to the window, and the window's shape."""
        k = depth.shape[0]
        shape = (self.width, self.width, LEVELS)
        steps = walk_steps(camera.max_ray_length, self.cell, shape)
        identity = torch.eye(3, device=depth.device, dtype=depth.dtype).expand(k, 3, 3)
        args = (
            depth.reshape(k, -1) * (1.0 - END_SHORTENING),
            camera.pixel_directions,
            camera_origin,
            camera_rotation,
            (origin.double() * self.cell).to(depth.dtype),
            identity,
            (0.0, 0.0, 0.0),
            self.cell,
            shape,
            float(camera.cfg.max_range),
            self.grid.cfg.free_on_no_return,
            steps,
        )
        if self.grid.backend == "numba":
            return self.grid._ray_setup_core(*args), shape
        return args, shape


def restart_update(builder, restart: Tensor, depth, camera, camera_origin, camera_rotation, position, rotation):
    """A map builder's step at which the envs ``restart`` start new episodes: rows ``[:n]`` of the frame are every
    env's (its episode's last frame), rows ``[n:]`` the first frames of the new episodes, in the order of
    ``restart``. Returns the maps of all rows (a tensor, or a dict of them, like ``builder.update``):
    ``update(rows[:n])``, then ``reset(restart)`` and ``update(rows[n:], ids=restart)``."""
    n = depth.shape[0] - restart.numel()
    frames = (depth, camera_origin, camera_rotation, position, rotation)
    ending = builder.update(frames[0][:n], camera, *(x[:n] for x in frames[1:]))
    builder.reset(restart)
    starting = builder.update(frames[0][n:], camera, *(x[n:] for x in frames[1:]), ids=restart)
    if isinstance(ending, dict):
        return {key: torch.cat([ending[key], starting[key]]) for key in ending}
    return torch.cat([ending, starting])


def restart_where(builder, finished: Tensor, depth, camera, camera_origin, camera_rotation, position, rotation):
    """:func:`restart_update` in fixed shapes, for sync-free steps: rows ``[:n]`` of the frame are every env's
    last frame, rows ``[n:]`` a first frame for every env, of which the envs ``finished`` [n] bool start their
    new episodes. Returns the maps of all 2n rows (rows ``[n:]`` meaningful where ``finished``): every env's
    update, then every env's fresh episode from an empty history, kept where ``finished``."""
    n = finished.shape[0]
    frames = (camera_origin, camera_rotation, position, rotation)
    ending = builder.update(depth[:n], camera, *(x[:n] for x in frames))
    before = [tensor.clone() for tensor in builder.state]
    builder.reset(torch.arange(n, device=finished.device))
    starting = builder.update(depth[n:], camera, *(x[n:] for x in frames))
    for tensor, old in zip(builder.state, before, strict=True):
        tensor.copy_(torch.where(finished.view(-1, *[1] * (tensor.dim() - 1)), tensor, old))
    return torch.cat([ending, starting])


def make_history(grid: Grid, n_envs: int) -> ExactHistory | AnchorHistory:
    """The visibility history of ``grid.cfg.history`` for ``n_envs`` envs."""
    return ExactHistory(grid, n_envs) if grid.cfg.history == "exact" else AnchorHistory(grid, n_envs)


def _rows(ids: Tensor | None, *tensors: Tensor) -> tuple[Tensor, ...]:
    return tensors if ids is None else tuple(t[ids] for t in tensors)


def _store(ids: Tensor | None, targets: tuple[Tensor, ...], values: tuple[Tensor, ...]) -> None:
    for target, value in zip(targets, values, strict=True):
        if ids is None:
            if value.data_ptr() != target.data_ptr():
                target.copy_(value)
        else:
            target[ids] = value


def _shifted(words: Tensor, shift: list[int]) -> Tensor:
    """Column words [W, W] of a window moved by ``shift`` (cells, x / y / z): new cell i holds old cell i + shift;
    cells that come into the window are empty."""
    dx, dy, dz = shift
    width = words.shape[0]
    out = torch.zeros_like(words)
    if abs(dx) >= width or abs(dy) >= width or abs(dz) >= LEVELS:
        return out
    x_new, x_old = slice(max(0, -dx), width - max(0, dx)), slice(max(0, dx), width - max(0, -dx))
    y_new, y_old = slice(max(0, -dy), width - max(0, dy)), slice(max(0, dy), width - max(0, -dy))
    block = words[x_old, y_old]
    if dz > 0:  # logical shift right: level l + dz becomes level l
        block = (block >> dz) & ((1 << (LEVELS - dz)) - 1)
    elif dz < 0:
        block = block << -dz
    out[x_new, y_new] = block
    return out


def _shifted_all(words: Tensor, shift: Tensor) -> Tensor:
    """:func:`_shifted` of every window at once: words [k, W, W] moved by ``shift`` [k, 3] (int64 cells)."""
    k, width, _ = words.shape
    cells = torch.arange(width, device=words.device)
    source_x, source_y = cells + shift[:, :1], cells + shift[:, 1:2]  # [k, W]: old cell of new cell i
    inside = ((source_x >= 0) & (source_x < width))[:, :, None] & ((source_y >= 0) & (source_y < width))[:, None, :]
    envs = torch.arange(k, device=words.device)[:, None, None]
    block = words[envs, source_x.clamp(0, width - 1)[:, :, None], source_y.clamp(0, width - 1)[:, None, :]]
    dz = shift[:, 2, None, None]  # [k, 1, 1]
    up, down = dz.clamp(0, LEVELS - 1), (-dz).clamp(0, LEVELS - 1)
    kept = torch.where(up > 0, (1 << (LEVELS - up).clamp_max(LEVELS - 1)) - 1, -1)  # logical shift right
    block = torch.where(dz > 0, (block >> up) & kept, block << down)
    return torch.where(inside & (dz.abs() < LEVELS), block, 0)


def _or_cells_torch(words: Tensor, cells: Tensor) -> None:
    """OR the window cells ``cells`` (global indices ``env * W * W * 64 + cell`` of ``_ray_voxels``; unused slots
    beyond) into ``words`` [k, W, W] in place."""
    # Fixed shapes throughout (no unique / mask select, which read their output size on the host): the unused
    # slots go to one dump cell past the words, and sorting marks each cell's first copy, so that every bit is
    # added once and the sum is the OR.
    cells = cells.reshape(-1).clamp_max(words.numel() * LEVELS).sort().values
    first = torch.ones_like(cells, dtype=torch.bool)
    first[1:] = cells[1:] != cells[:-1]
    bits = torch.zeros(words.numel() + 1, dtype=torch.int64, device=words.device)
    bits.scatter_add_(0, cells >> 6, first.long() << (cells & 63))
    words |= bits[:-1].view_as(words)


def _view_pose(cell: float, origin: Tensor, position: Tensor, rotation: Tensor) -> Tensor:
    """[k, 5] float64: the drone in window-cell coordinates (x, y, z) and the (cos, sin) of the local grid's yaw."""
    drone = (position.double() - origin.double() * cell) / cell
    return torch.cat([drone, rotation[:, 0, :1].double(), rotation[:, 1, :1].double()], -1)


def _view_geometry(grid: Grid, cell: float, pose: Tensor):
    """Inputs of the torch view (:func:`_view_torch`), float64 in window-cell units, from ``pose`` [k, 5] of
    :func:`_view_pose`: (grid-column centres in the window [k, X, Y, 2], per-env (cos, sin, AABB bound,
    rotated-axes bound) [k, 4], level masks [k, Z] int64, first candidate window column per axis [k, X, Y, 2]
    int64); the numba kernel (``gridmap_cpu._view_env``) computes the same per env, operation for operation.

    A grid column is a square of half side ``h = voxel_size / (2 cell)`` rotated by the yaw; its axis-aligned
    bounding box has half side ``e = h (|cos| + |sin|)`` and a window cell's projection on a rotated axis has half
    length ``(|cos| + |sin|) / 2``, so the two overlap iff ``|d_x|, |d_y| < 1/2 + e`` and the rotated components
    of d are ``< h + (|cos| + |sin|) / 2`` (d: cell centre minus column centre). At most 7 window columns per axis
    pass the first test (an open interval of length 1 + 2 e <= 1 + 2 sqrt(2) h: :func:`candidates` per axis)."""
    nx, ny, nz = grid.shape
    f64, device = torch.float64, pose.device
    drone, cos, sin = pose[:, :3], pose[:, 3], pose[:, 4]
    x = (grid.low[0] + (torch.arange(nx, device=device, dtype=f64) + 0.5) * grid.voxel_size) / cell
    y = (grid.low[1] + (torch.arange(ny, device=device, dtype=f64) + 0.5) * grid.voxel_size) / cell
    x, y = x[None, :, None], y[None, None, :]
    c, s = cos[:, None, None], sin[:, None, None]
    centre = torch.stack([drone[:, 0, None, None] + c * x - s * y, drone[:, 1, None, None] + s * x + c * y], -1)
    half = grid.voxel_size / (2 * cell)
    spread = cos.abs() + sin.abs()
    axes = torch.stack([cos, sin, 0.5 + half * spread, half + 0.5 * spread], -1)
    start = (torch.floor(centre - 1.0 - (half * spread)[:, None, None, None]) + 1.0).long()
    levels = torch.arange(nz, device=device, dtype=f64)
    bottom = drone[:, 2:3] + (grid.low[2] + levels * grid.voxel_size) / cell  # [k, Z]
    first = torch.floor(bottom).clamp(0, LEVELS).long()
    last = (torch.ceil(bottom + grid.voxel_size / cell) - 1).clamp(-1, LEVELS - 1).long()
    masks = torch.where(last >= first, _bit_range(first, last), torch.zeros_like(first))
    return centre, axes, masks, start


def _bit_range(first: Tensor, last: Tensor) -> Tensor:
    """int64 words with bits ``first..last`` set (where ``0 <= first <= last <= 63``): ``2^(last + 1) - 2^first``
    in two's complement, with ``2^64 = 0`` for ``last = 63``."""
    ones = torch.ones_like(first)
    upper = torch.where(last >= LEVELS - 1, 0, ones << (last + 1).clamp(0, LEVELS - 1))
    return upper - (ones << first.clamp(0, LEVELS - 1))


def candidates(grid: Grid, cell: float) -> int:
    """Window columns per axis that can overlap a grid column: the integers in an open interval of length
    ``1 + 2 sqrt(2) h`` (``h``: half the voxel side in cells), at most ``floor(1 + 2 sqrt(2) h) + 1``."""
    return math.floor(1.0 + 2.0 * math.sqrt(2.0) * grid.voxel_size / (2 * cell)) + 1


def _view_torch(words: Tensor, centre: Tensor, axes: Tensor, masks: Tensor, start: Tensor, span: int) -> Tensor:
    """The view [k, X, Y, Z] bool of ``words`` [k, W, W] (the torch reference of ``gridmap_cpu.history_update``'s
    view: same tests, same arithmetic): per grid column, the OR of the words of the window columns that overlap
    it, tested against each level's mask."""
    k, width = words.shape[0], words.shape[1]
    cos, sin, bound_xy, bound_uv = (a[:, None, None] for a in axes.unbind(-1))
    flat = words.reshape(-1)
    env = torch.arange(k, device=words.device)[:, None, None] * (width * width)
    column = torch.zeros(centre.shape[:3], dtype=torch.int64, device=words.device)
    for a in range(span):
        i = start[..., 0] + a
        d_x = i.double() + 0.5 - centre[..., 0]
        for b in range(span):
            j = start[..., 1] + b
            d_y = j.double() + 0.5 - centre[..., 1]
            overlap = (
                (i >= 0) & (i < width) & (j >= 0) & (j < width)
                & (d_x.abs() < bound_xy) & (d_y.abs() < bound_xy)
                & ((cos * d_x + sin * d_y).abs() < bound_uv) & ((cos * d_y - sin * d_x).abs() < bound_uv)
            )  # fmt: skip
            index = env + i.clamp(0, width - 1) * width + j.clamp(0, width - 1)
            column |= torch.where(overlap, flat[index], 0)
    return (column[..., None] & masks[:, None, None, :]) != 0
