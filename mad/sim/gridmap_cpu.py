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
    first_x, first_y, first_z, gap_x, gap_y, gap_z, stride_z, delta_x, delta_y = constants
    marks = torch.zeros(n * n_voxels, dtype=torch.uint8)
    _threads()
    _walk(
        *(_array(t) for t in (index, total, first_x, first_y, first_z, gap_x, gap_y, gap_z)),
        *(_array(t) for t in (delta_x + stride_z, delta_y + stride_z, stride_z)),
        *shape,
        marks.numpy(),
    )
    return marks.view(torch.bool).view(n, n_voxels)


@numba.njit(parallel=True, cache=True, nogil=True, boundscheck=False)
def _walk(index, total, first_x, first_y, first_z, gap_x, gap_y, gap_z, step_x, step_y, step_z, nx, ny, nz, marks):
    """The traversal loop of ``gridmap._walk_chunk``, per ray: ``total`` steps after the first voxel, each moving
    one voxel along the axis whose next plane crossing ``first_a + k_a * gap_a`` comes first (ties x, y, z).

    The voxel coordinates are tracked too and a walk stops where it would leave the grid: that can only happen at
    a measure-zero tie at the segment's end (an end on a voxel edge, resolved by rounding), and it keeps every
    store inside the env's own block of ``marks``."""
    n, p = index.shape
    n_voxels = nx * ny * nz
    zero, one = first_x.dtype.type(0), first_x.dtype.type(1)  # counters in the rays' dtype, like the torch walk
    for env in prange(n):
        for ray in range(p):
            count = int(total[env, ray])
            if count < 0:
                continue
            voxel = int(index[env, ray])
            local = voxel - env * n_voxels
            if local < 0 or local >= n_voxels:
                continue
            ix, iy, iz = local // (ny * nz), (local // nz) % ny, local % nz
            marks[voxel] = 1
            f_x, f_y, f_z = first_x[env, ray], first_y[env, ray], first_z[env, ray]
            g_x, g_y, g_z = gap_x[env, ray], gap_y[env, ray], gap_z[env, ray]
            s_x, s_y, s_z = int(step_x[env, ray]), int(step_y[env, ray]), int(step_z[env, ray])
            d_x, d_y, d_z = (1 if s_x > 0 else -1), (1 if s_y > 0 else -1), (1 if s_z > 0 else -1)
            k_x, k_y, k_z = zero, zero, zero  # crossings so far
            t_x, t_y, t_z = f_x, f_y, f_z
            for _ in range(count):
                if t_x <= t_y and t_x <= t_z:
                    k_x += one
                    ix += d_x
                    voxel += s_x
                    t_x = f_x + k_x * g_x
                elif t_y <= t_z:
                    k_y += one
                    iy += d_y
                    voxel += s_y
                    t_y = f_y + k_y * g_y
                else:
                    k_z += one
                    iz += d_z
                    voxel += s_z
                    t_z = f_z + k_z * g_z
                if ix < 0 or ix >= nx or iy < 0 or iy >= ny or iz < 0 or iz >= nz:
                    break
                marks[voxel] = 1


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
