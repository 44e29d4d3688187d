"""Numba CPU kernel of the lifted depth encoder's lift (``networks.LiftedDepthEncoder.lift``).

The torch version is the reference and runs on any device; on CPU its dozen passes over [N, P, S + 1, 3] tensors
cost about as much as a world-model update's decoder, while one loop per frame that writes its own voxels costs a
few milliseconds. Same points and voxels: the kernel repeats the torch arithmetic in float32 (a point that lands
within rounding of a voxel face may fall on either side; the tests bound how often).
"""

from __future__ import annotations

import numba
import numpy as np
import torch
from numba import prange
from torch import Tensor

from mad.sim.gridmap_cpu import _threads


def lift_image(
    depth: Tensor, camera: Tensor, origin: Tensor, directions: Tensor, fractions: Tensor, max_range: float,
    grid_low: Tensor, voxel_size: float, grid_shape: tuple[int, int, int],
) -> Tensor:  # fmt: skip
    """The lifted image [N, 5 Z, X, Y] float32 (``LiftedDepthEncoder.lift``) of depth [N, P] seen by cameras
    ``camera`` [N, 3, 3] (local_from_camera) at ``origin`` [N, 3] (local frame), pixel ``directions`` [P, 3],
    free samples at ``fractions`` [S] of each ray."""
    n = depth.shape[0]
    x, y, z = grid_shape
    out = torch.empty(n, 5 * z, x, y, dtype=torch.float32)
    _threads()
    arrays = (t.detach().float().contiguous().numpy() for t in (depth, camera, origin, directions, fractions, grid_low))
    _lift(*arrays, np.float32(max_range), np.float32(voxel_size), z, out.numpy())
    return out


@numba.njit(parallel=True, cache=True, nogil=True, boundscheck=False)
def _lift(depth, camera, origin, directions, fractions, grid_low, max_range, voxel_size, nz, out):
    nx, ny = out.shape[2], out.shape[3]
    half = np.float32(0.5)
    for env in prange(depth.shape[0]):
        sums = np.zeros((5, nx, ny, nz), np.float32)
        rotation = camera[env]
        ray = np.empty(3, np.float32)
        scaled = np.empty(3, np.float32)
        for pixel in range(depth.shape[1]):
            d = min(depth[env, pixel], max_range)
            for axis in range(3):
                ray[axis] = (
                    rotation[axis, 0] * directions[pixel, 0]
                    + rotation[axis, 1] * directions[pixel, 1]
                    + rotation[axis, 2] * directions[pixel, 2]
                )
            for sample in range(fractions.shape[0] + 1):
                last = sample == fractions.shape[0]
                if last and d >= max_range:
                    break
                along = d if last else d * fractions[sample]
                for axis in range(3):
                    scaled[axis] = (origin[env, axis] + along * ray[axis] - grid_low[axis]) / voxel_size
                if not (0 <= scaled[0] < nx and 0 <= scaled[1] < ny and 0 <= scaled[2] < nz):
                    continue
                i, j, k = int(np.floor(scaled[0])), int(np.floor(scaled[1])), int(np.floor(scaled[2]))
                if last:
                    sums[0, i, j, k] += 1
                    sums[2, i, j, k] += scaled[0] - i - half
                    sums[3, i, j, k] += scaled[1] - j - half
                    sums[4, i, j, k] += scaled[2] - k - half
                else:
                    sums[1, i, j, k] += 1
        for i in range(nx):
            for j in range(ny):
                for k in range(nz):
                    hits = sums[0, i, j, k]
                    out[env, k, i, j] = np.log1p(hits)
                    out[env, nz + k, i, j] = np.log1p(sums[1, i, j, k])
                    for axis in range(3):
                        out[env, (2 + axis) * nz + k, i, j] = sums[2 + axis, i, j, k] / max(hits, np.float32(1.0))
