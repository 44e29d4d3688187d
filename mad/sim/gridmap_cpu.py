"""Numba CPU kernels for the scatter-heavy parts of the grid maps (``GridConfig.backend = "numba"``).

On CPU the torch kernels of :mod:`mad.sim.gridmap` spend most of their time writing millions of scattered
indices (every (ray, step) slot of the visibility walk, every anchor of the carry-over); here each env is one
task of a ``prange`` loop that writes only its own voxels, so the writes are plain stores, race free and
deterministic for any thread count. The geometry before the writes (the walk setup, the relative pose) stays in
torch and is shared with the reference path; these kernels reproduce its arithmetic operation for operation in
the same dtype, so both backends give identical maps (the tests check it against the same oracles).

Kernels are compiled on first use and cached on disk (``cache=True``); they run on ``torch.get_num_threads()``
threads of numba's own ``workqueue`` pool (its OpenMP layer would share, and reconfigure, the OpenMP runtime that
torch runs on: torch's thread count changes and every small torch op slows down by milliseconds). Set
``NUMBA_THREADING_LAYER`` to choose another layer.
"""

from __future__ import annotations

import os

import numba
import numpy as np
import torch
from numba import prange
from torch import Tensor

if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"

MAX_LEVELS = 62  # the carry-over packs a column's levels into one int64 word


def _threads() -> None:
    numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))


def _array(tensor: Tensor) -> np.ndarray:
    return tensor.detach().contiguous().numpy()


def mark_segments(index: Tensor, total: Tensor, constants: tuple[Tensor, ...], shape) -> Tensor:
    """Marks [n, V] bool of the walks set up by ``gridmap._ray_setup_core``: first voxel (global flat index
    ``env * V + voxel``) ``index`` [n, P], walk length ``total`` [n, P] (-1: nothing) and its constants; ``shape``
    (X, Y, Z) of the grid."""
    n = index.shape[0]
    n_voxels = shape[0] * shape[1] * shape[2]
    words = torch.zeros(n, -(-n_voxels // 64), dtype=torch.int64)
    or_segments(words, index, total, constants, shape)
    bits = torch.arange(64, dtype=torch.int64)
    return ((words[..., None] >> bits) & 1).bool().view(n, -1)[:, :n_voxels]


def or_segments(words: Tensor, index: Tensor, total: Tensor, constants: tuple[Tensor, ...], shape) -> None:
    """OR the voxels of the walks (as in :func:`mark_segments`) into the bit words ``words`` [n, ceil(V / 64)]
    int64 in place: voxel v of env e is bit ``v % 64`` of ``words[e, v // 64]``."""
    _threads()
    _walk(*_walk_arrays(index, total, constants), *shape, words.numpy())


def _walk_arrays(index: Tensor, total: Tensor, constants: tuple[Tensor, ...]) -> list[np.ndarray]:
    first_x, first_y, first_z, gap_x, gap_y, gap_z, stride_z, delta_x, delta_y = constants
    return [
        *(_array(t) for t in (index, total, first_x, first_y, first_z, gap_x, gap_y, gap_z)),
        *(_array(t) for t in (delta_x + stride_z, delta_y + stride_z, stride_z)),
    ]


@numba.njit(parallel=True, cache=True, nogil=True, boundscheck=False)
def _walk(index, total, first_x, first_y, first_z, gap_x, gap_y, gap_z, step_x, step_y, step_z, nx, ny, nz, words):
    """:func:`_walk_env` for every env (one ``prange`` task each)."""
    for env in prange(index.shape[0]):
        _walk_env(env, index, total, first_x, first_y, first_z, gap_x, gap_y, gap_z, step_x, step_y, step_z,
                  nx, ny, nz, words[env])  # fmt: skip


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always")
def _walk_env(env, index, total, first_x, first_y, first_z, gap_x, gap_y, gap_z, step_x, step_y, step_z,
              nx, ny, nz, row):  # fmt: skip
    """The traversal loop of ``gridmap._walk_chunk`` for the rays of one env: ``total`` steps after the first
    voxel, each moving one voxel along the axis whose next plane crossing ``first_a + k_a * gap_a`` comes first
    (ties x, y, z); every voxel visited sets its bit in ``row`` (the env's bit words).

    A walk stops where its index would leave the env's voxels: that can only happen at a measure-zero tie at the
    segment's end (an end on a voxel edge, resolved by rounding), and it keeps every store inside ``row``."""
    n_voxels = nx * ny * nz
    zero, one = first_x.dtype.type(0), first_x.dtype.type(1)  # counters in the rays' dtype, like the torch walk
    for ray in range(index.shape[1]):
        count = int(total[env, ray])
        if count < 0:
            continue
        voxel = int(index[env, ray]) - env * n_voxels
        if voxel < 0 or voxel >= n_voxels:
            continue
        row[voxel >> 6] |= np.int64(1) << (voxel & 63)
        f_x, f_y, f_z = first_x[env, ray], first_y[env, ray], first_z[env, ray]
        g_x, g_y, g_z = gap_x[env, ray], gap_y[env, ray], gap_z[env, ray]
        s_x, s_y, s_z = int(step_x[env, ray]), int(step_y[env, ray]), int(step_z[env, ray])
        k_x, k_y, k_z = zero, zero, zero  # crossings so far
        t_x, t_y, t_z = f_x, f_y, f_z
        for _ in range(count):
            if t_x <= t_y and t_x <= t_z:
                k_x += one
                voxel += s_x
                t_x = f_x + k_x * g_x
            elif t_y <= t_z:
                k_y += one
                voxel += s_y
                t_y = f_y + k_y * g_y
            else:
                k_z += one
                voxel += s_z
                t_z = f_z + k_z * g_z
            if voxel < 0 or voxel >= n_voxels:
                break
            row[voxel >> 6] |= np.int64(1) << (voxel & 63)


def carry_columns(
    previous: Tensor, planar: Tensor, offset: Tensor, move: Tensor, anchor_x: Tensor, anchor_y: Tensor, shape
) -> Tensor:
    """The 8-anchor carry-over [n, V] bool of ``previous`` [n, V] from the relative pose of
    ``gridmap._carry_frame`` (``planar`` [n, 2, 2], ``offset`` [n, 2], ``move`` [n], voxel units) and the anchor
    coordinates ``anchor_x`` [X, 2], ``anchor_y`` [Y, 2] of ``gridmap._anchor_axes``."""
    nx, ny, nz = shape
    if nz > MAX_LEVELS:
        raise ValueError(f"the numba carry-over supports at most {MAX_LEVELS} grid levels, got {nz}")
    n = previous.shape[0]
    out = torch.zeros(n, nx * ny * nz, dtype=torch.uint8)
    _threads()
    _carry(
        _array(previous.view(torch.uint8).view(n, nx, ny, nz)),
        *(_array(t) for t in (planar, offset, move, anchor_x, anchor_y)),
        out.numpy().reshape(n, nx, ny, nz),
    )
    return out.view(torch.bool)


@numba.njit(parallel=True, cache=True, nogil=True, boundscheck=False)
def _carry(previous, planar, offset, move, anchor_x, anchor_y, out):
    """Per env: each column's levels as one bit word, shifted by the two level shifts of its z anchors, OR-ed into
    the destination columns of its four (x, y) anchors (``floor(planar @ anchor + offset)``)."""
    n, nx, ny, nz = previous.shape
    full = (np.int64(1) << nz) - 1
    quarter, three_quarters = move.dtype.type(0.25), move.dtype.type(0.75)
    for env in prange(n):
        low_shift = int(np.floor(quarter + move[env]))
        high_shift = int(np.floor(three_quarters + move[env]))
        words = np.zeros((nx, ny), np.int64)
        for ix in range(nx):
            for iy in range(ny):
                column = np.int64(0)
                for iz in range(nz):
                    if previous[env, ix, iy, iz]:
                        column |= np.int64(1) << iz
                if column == 0:
                    continue
                moved = np.int64(0)
                for shift in (low_shift, high_shift):
                    if 0 <= shift < nz:
                        moved |= column << shift
                    elif -nz < shift < 0:
                        moved |= column >> -shift
                moved &= full
                if moved == 0:
                    continue
                for a in range(2):
                    for b in range(2):
                        cell_x = np.floor(
                            planar[env, 0, 0] * anchor_x[ix, a] + offset[env, 0] + planar[env, 0, 1] * anchor_y[iy, b]
                        )
                        cell_y = np.floor(
                            planar[env, 1, 0] * anchor_x[ix, a] + offset[env, 1] + planar[env, 1, 1] * anchor_y[iy, b]
                        )
                        if 0 <= cell_x < nx and 0 <= cell_y < ny:
                            words[int(cell_x), int(cell_y)] |= moved
        for ix in range(nx):
            for iy in range(ny):
                word = words[ix, iy]
                if word:
                    for iz in range(nz):
                        out[env, ix, iy, iz] = (word >> iz) & 1


def history_update(
    words: Tensor, walk: tuple, window_shape, pose: Tensor, constants: tuple, grid_shape, span: int, fresh=None
) -> Tensor:
    """The exact history's update in one pass per env: OR the cells of the walks ``walk`` = (index, total,
    constants) of ``gridmap._ray_setup_core`` over the window of shape ``window_shape`` into ``words`` [k, W, W]
    int64 (in place), then the view [k, X, Y, Z] bool (``grid_shape``) of the grid at ``pose`` [k, 5] float64
    (``visibility_history._view_pose``; ``constants``: grid low corner x, y, z, voxel side and window cell side
    in metres) over ``span`` candidate window columns per axis: the geometry of
    ``visibility_history._view_geometry`` and the tests of ``_view_torch``, operation for operation. Per env, the
    view reads the words its walk has just brought into cache. Rows beyond ``words``' envs (new episodes) mark
    ``fresh`` [m, W, W]."""
    nx, ny, nz = grid_shape
    out = torch.zeros(pose.shape[0], nx, ny, nz, dtype=torch.uint8)
    _threads()
    fresh = words[:0] if fresh is None else fresh
    low_x, low_y, low_z, voxel, cell = (float(c) for c in constants)
    _mark_and_view(*_walk_arrays(*walk), *window_shape, words.numpy(), fresh.numpy(), _array(pose),
                   low_x, low_y, low_z, voxel, cell, span, out.numpy())  # fmt: skip
    return out.view(torch.bool)


@numba.njit(parallel=True, cache=True, nogil=True, boundscheck=False)
def _mark_and_view(index, total, first_x, first_y, first_z, gap_x, gap_y, gap_z, step_x, step_y, step_z,
                   wx, wy, wz, words, fresh, pose, low_x, low_y, low_z, voxel, cell, span, out):  # fmt: skip
    n = words.shape[0]
    for row in prange(index.shape[0]):
        target = words[row] if row < n else fresh[row - n]
        _walk_env(row, index, total, first_x, first_y, first_z, gap_x, gap_y, gap_z, step_x, step_y, step_z,
                  wx, wy, wz, target.reshape(wx * wy))  # fmt: skip
        _view_env(target, pose[row], low_x, low_y, low_z, voxel, cell, span, out[row])


@numba.njit(cache=True, nogil=True, boundscheck=False, inline="always")
def _view_env(words, pose, low_x, low_y, low_z, voxel, cell, span, out):
    """One env's view: per grid column (centre and candidate window columns as ``_view_geometry`` computes them),
    the OR of the level words of the window columns whose square overlaps the column's rotated square
    (separating axes: window x, y and the grid's rotated x, y; strict), then one AND per level mask."""
    nx, ny, nz = out.shape
    width = words.shape[0]
    levels = 64
    drone_x, drone_y, drone_z, cos, sin = pose[0], pose[1], pose[2], pose[3], pose[4]
    half = voxel / (2 * cell)
    spread = abs(cos) + abs(sin)
    bound_xy = 0.5 + half * spread
    bound_uv = half + 0.5 * spread
    margin = half * spread
    masks = np.zeros(nz, np.int64)
    for iz in range(nz):
        bottom = drone_z + (low_z + iz * voxel) / cell
        first = min(max(np.floor(bottom), 0.0), float(levels))
        last = min(max(np.ceil(bottom + voxel / cell) - 1, -1.0), float(levels - 1))
        if last >= first:
            upper = np.int64(0) if last >= levels - 1 else np.int64(1) << np.int64(last + 1)
            masks[iz] = upper - (np.int64(1) << np.int64(first))
    for ix in range(nx):
        x = (low_x + (ix + 0.5) * voxel) / cell
        for iy in range(ny):
            y = (low_y + (iy + 0.5) * voxel) / cell
            q_x = drone_x + cos * x - sin * y
            q_y = drone_y + sin * x + cos * y
            start_x = np.int64(np.floor(q_x - 1.0 - margin) + 1.0)
            start_y = np.int64(np.floor(q_y - 1.0 - margin) + 1.0)
            column = np.int64(0)
            for a in range(span):
                i = start_x + a
                if i < 0 or i >= width:
                    continue
                d_x = i + 0.5 - q_x
                if abs(d_x) >= bound_xy:
                    continue
                for b in range(span):
                    j = start_y + b
                    if j < 0 or j >= width:
                        continue
                    word = words[i, j]
                    if word & ~column == 0:  # nothing new: skip the overlap tests
                        continue
                    d_y = j + 0.5 - q_y
                    if abs(d_y) >= bound_xy:
                        continue
                    if abs(cos * d_x + sin * d_y) >= bound_uv or abs(cos * d_y - sin * d_x) >= bound_uv:
                        continue
                    column |= word
            if column == 0:
                continue
            for iz in range(nz):
                if column & masks[iz]:
                    out[ix, iy, iz] = 1
