"""Building blocks: MLPs with layer norm, the depth CNN encoder and its transposed-convolution decoder, the dense
and 3-D transposed-convolution grid-map decoders.

DreamerV3 style: every hidden layer is ``Linear -> LayerNorm -> SiLU`` (convolutions: ``Conv -> GroupNorm(1) ->
SiLU``, a layer norm over channels and pixels), no biases before a norm.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from mad.sim.frames import body_rotation


class MLP(nn.Sequential):
    """``layers`` hidden blocks of ``units`` (Linear, LayerNorm, SiLU), then a linear output of ``out`` (none if
    ``out`` is 0)."""

    def __init__(self, inputs: int, out: int, units: int, layers: int):
        blocks: list[nn.Module] = []
        width = inputs
        for _ in range(layers):
            blocks += [nn.Linear(width, units, bias=False), nn.LayerNorm(units), nn.SiLU()]
            width = units
        if out:
            blocks.append(nn.Linear(width, out))
        super().__init__(*blocks)
        self.out_features = out or width


def _stage_shapes(height: int, width: int, channels: int, stages: int) -> list[tuple[int, int, int]]:
    """(C, H, W) after each stride-2 stage (kernel 4, padding 1: H -> floor(H / 2))."""
    shapes, h, w = [], height, width
    for stage in range(stages):
        h, w = h // 2, w // 2
        shapes.append((channels * 2**stage, h, w))
    return shapes


class DepthEncoder(nn.Module):
    """Depth image [..., H, W] (metres) -> feature [..., out]: ``depth / max_range`` through ``stages`` stride-2
    convolutions of ``channels * 2^k`` channels, flattened, then Linear -> LayerNorm -> SiLU."""

    def __init__(self, height: int, width: int, max_range: float, channels: int, stages: int, out: int):
        super().__init__()
        if min(height, width) < 2**stages:
            raise ValueError(f"a {height}x{width} image is too small for {stages} stride-2 stages")
        self.max_range = max_range
        self.shapes = _stage_shapes(height, width, channels, stages)
        blocks: list[nn.Module] = []
        inputs = 1
        for c, _, _ in self.shapes:
            blocks += [nn.Conv2d(inputs, c, 4, stride=2, padding=1, bias=False), nn.GroupNorm(1, c), nn.SiLU()]
            inputs = c
        self.convs = nn.Sequential(*blocks)
        c, h, w = self.shapes[-1]
        self.project = nn.Sequential(nn.Linear(c * h * w, out, bias=False), nn.LayerNorm(out), nn.SiLU())
        self.out_features = out

    def forward(self, depth: Tensor) -> Tensor:
        lead = depth.shape[:-2]
        x = (depth / self.max_range).reshape(-1, 1, *depth.shape[-2:])
        return self.project(self.convs(x).flatten(1)).reshape(*lead, -1)


class DepthDecoder(nn.Module):
    """Feature [..., inputs] -> normalised depth image [..., H, W] (``depth / max_range``): the mirror of
    :class:`DepthEncoder` with transposed convolutions sized to land exactly on each stage's shape."""

    def __init__(self, inputs: int, height: int, width: int, channels: int, stages: int):
        super().__init__()
        self.shapes = [*_stage_shapes(height, width, channels, stages)[::-1], (1, height, width)]
        c, h, w = self.shapes[0]
        self.project = nn.Linear(inputs, c * h * w)
        self.ups = nn.ModuleList()
        self.norms = nn.ModuleList()
        for (c_in, _, _), (c_out, _, _) in zip(self.shapes[:-1], self.shapes[1:], strict=True):
            self.ups.append(nn.ConvTranspose2d(c_in, c_out, 4, stride=2, padding=1))
            self.norms.append(nn.Sequential(nn.GroupNorm(1, c_out), nn.SiLU()) if c_out > 1 else nn.Identity())

    def forward(self, feature: Tensor) -> Tensor:
        lead = feature.shape[:-1]
        x = self.project(feature.reshape(-1, feature.shape[-1])).view(-1, *self.shapes[0])
        for up, norm, (_, h, w) in zip(self.ups, self.norms, self.shapes[1:], strict=True):
            x = norm(up(x, output_size=(h, w)))
        return x.reshape(*lead, *self.shapes[-1][1:])


class DenseGridDecoder(nn.Module):
    """One LayerNorm MLP per map: feature [..., inputs] -> logits [..., maps, X * Y * Z]."""

    def __init__(self, inputs: int, shape: tuple[int, int, int], maps: int, units: int, layers: int):
        super().__init__()
        self.maps = nn.ModuleList(MLP(inputs, math.prod(shape), units, layers) for _ in range(maps))

    def forward(self, feature: Tensor) -> Tensor:
        return torch.stack([head(feature) for head in self.maps], -2)


def _upsampling_plan(shape: tuple[int, ...], stages: int) -> tuple[tuple[int, ...], list[tuple[int, ...]]]:
    """(coarse shape, per-stage strides from coarse to fine): an axis doubles in a stage while it halves evenly
    (even and at least 4 there), else keeps its size."""
    strides, current = [], tuple(shape)
    for _ in range(stages):
        stride = tuple(2 if n % 2 == 0 and n >= 4 else 1 for n in current)
        strides.append(stride)
        current = tuple(n // s for n, s in zip(current, stride, strict=True))
    return current, strides[::-1]


class ConvGridDecoder(nn.Module):
    """Feature [..., inputs] -> logits [..., maps, X * Y * Z] decoded in plan view: a coarse X-Y feature image
    through ``stages`` 2-D transposed convolutions whose last output channels are the (map, level) pairs.

    Weights are shared across the horizontal plane, where the robocentric maps move as the drone flies, so an
    obstacle learnt at one place is decoded at every other (the dense head learns each voxel on its own). Levels
    are channels rather than a third convolved axis: 3-D convolutions of the same width ran 4x slower on CPU.
    Channels halve per stage down to ``channels``; stride-2 axes use kernel 4 and padding 1 (exact doubling),
    stride-1 axes kernel 3 and padding 1 (same size)."""

    def __init__(self, inputs: int, shape: tuple[int, int, int], maps: int, channels: int, stages: int):
        super().__init__()
        self.shape, self.maps = tuple(shape), maps
        self.coarse, strides = _upsampling_plan(self.shape[:2], stages)
        self.width = channels * 2 ** (stages - 1)
        volume = self.width * math.prod(self.coarse)
        self.project = nn.Sequential(nn.Linear(inputs, volume, bias=False), nn.LayerNorm(volume), nn.SiLU())
        blocks: list[nn.Module] = []
        width = self.width
        for index, stride in enumerate(strides):
            last = index == stages - 1
            out = maps * self.shape[2] if last else width // 2
            kernel = tuple(4 if s == 2 else 3 for s in stride)
            blocks.append(nn.ConvTranspose2d(width, out, kernel, stride, padding=1, bias=last))
            if not last:
                blocks += [nn.GroupNorm(1, out), nn.SiLU()]
            width = out
        self.ups = nn.Sequential(*blocks)

    def forward(self, feature: Tensor) -> Tensor:
        lead = feature.shape[:-1]
        (x, y, z), n = self.shape, math.prod(self.shape)
        image = self.project(feature.reshape(-1, feature.shape[-1])).view(-1, self.width, *self.coarse)
        image = image.contiguous(memory_format=torch.channels_last)  # oneDNN's fast layout on CPU (~7 % per update)
        logits = self.ups(image).reshape(-1, self.maps, z, x, y).permute(0, 1, 3, 4, 2)  # [N, maps, X, Y, Z]
        return logits.reshape(*lead, self.maps, n)


class LiftedDepthEncoder(nn.Module):
    """Depth image [..., H, W] (metres) and body z axis ``up`` [..., 3] (local frame) -> feature [..., out]: the
    frame lifted into the robocentric grid, then encoded in plan view.

    The known camera geometry (pixel directions with unit forward component, mount offset and nominal mount
    rotation) and the attitude that ``up`` gives (``body_rotation``'s convention: body x in the vertical plane of
    the heading) place every pixel's return, and ``free_samples`` evenly spaced points of its ray before it (to
    ``max_range`` for a pixel without a return), in the grid's voxels; per voxel the counts of hits and of free
    samples (``log1p``-scaled) and the mean offset of its hits from its centre (in voxels: where in the voxel the
    surface lies, which decides whether the centre is inside) are an image of ``5 Z`` channels over the X-Y plane,
    encoded by ``stages`` stride-2
    convolutions (``channels * 2^k``), flattened, then Linear -> LayerNorm -> SiLU. Why: the decoders must place
    obstacle surfaces at the right voxel, and a CNN on the perspective image learns that transform slowly; here it
    is given, and the model learns what the observation means (shapes behind surfaces, memory, motion). No pose
    enters: the grid moves with the drone, as the maps do; the mount's random jitter stays unknown."""

    def __init__(
        self,
        pixel_directions: Tensor,
        mount_offset: Tensor,
        mount_rotation: Tensor,
        max_range: float,
        grid_low: tuple[float, float, float],
        voxel_size: float,
        grid_shape: tuple[int, int, int],
        channels: int,
        stages: int,
        out: int,
        free_samples: int = 6,
    ):
        super().__init__()
        self.max_range, self.voxel_size = float(max_range), float(voxel_size)
        self.grid_shape = tuple(grid_shape)
        self.register_buffer("pixel_directions", pixel_directions.float().clone(), persistent=False)  # [P, 3]
        self.register_buffer("mount_offset", mount_offset.float().clone(), persistent=False)  # [3] body frame
        self.register_buffer("mount_rotation", mount_rotation.float().clone(), persistent=False)  # body_from_camera
        self.register_buffer("grid_low", torch.tensor(grid_low, dtype=torch.float32), persistent=False)
        fractions = (torch.arange(free_samples, dtype=torch.float32) + 0.5) / free_samples
        self.register_buffer("fractions", fractions, persistent=False)  # [S] along each ray, before its end
        x, y, z = self.grid_shape
        coarse, strides = _upsampling_plan((x, y), stages)
        blocks: list[nn.Module] = []
        inputs = 5 * z
        for stage, stride in enumerate(strides[::-1]):
            c = channels * 2**stage
            if stage == 0:  # a patch embedding: kernel = stride, a quarter of the FLOPs of the 5 Z input channels
                kernel, padding = stride, 0
            else:
                kernel, padding = tuple(4 if s == 2 else 3 for s in stride), 1
            blocks += [nn.Conv2d(inputs, c, kernel, stride, padding, bias=False), nn.GroupNorm(1, c), nn.SiLU()]
            inputs = c
        self.convs = nn.Sequential(*blocks)
        self.project = nn.Sequential(
            nn.Linear(inputs * math.prod(coarse), out, bias=False), nn.LayerNorm(out), nn.SiLU()
        )
        self.out_features = out

    def lift(self, depth: Tensor, up: Tensor) -> Tensor:
        """The plan-view image [N, 5 Z, X, Y] of the frames ``depth`` [N, H, W] seen at attitude ``up`` [N, 3]:
        channels (feature, level), features log1p hit count, log1p free-sample count, mean hit offset from the
        voxel centre in voxels along x, y, z (numba on CPU, :meth:`lift_sums` elsewhere and when traced for export)."""
        n = depth.shape[0]
        heading = torch.tensor([1.0, 0.0], device=up.device).expand(n, 2)
        body = body_rotation(up.float(), heading)  # [N, 3, 3] local_from_body (the heading is local x)
        camera = body @ self.mount_rotation  # local_from_camera
        origin = body @ self.mount_offset  # [N, 3]
        depth = depth.reshape(n, -1)
        if depth.device.type == "cpu" and not torch.compiler.is_compiling():  # (tracing, e.g. ONNX export: torch)
            from mad.models.lift_cpu import lift_image

            geometry = (self.max_range, self.grid_low, self.voxel_size, self.grid_shape)
            return lift_image(depth, camera, origin, self.pixel_directions, self.fractions, *geometry)
        sums = self.lift_sums(depth, camera, origin)
        mean_offset = sums[:, 2:] / sums[:, :1].clamp_min(1.0)
        features = torch.cat([torch.log1p(sums[:, :2]), mean_offset], 1)  # [N, 5, X, Y, Z]
        return features.permute(0, 1, 4, 2, 3).reshape(n, -1, *self.grid_shape[:2])

    def lift_sums(self, depth: Tensor, camera: Tensor, origin: Tensor) -> Tensor:
        """The torch reference of the lift (any device): sums [N, 5, X, Y, Z] (hit count, free-sample count,
        summed hit offsets) of depth [N, P] seen by cameras ``camera`` [N, 3, 3] (local_from_camera) at
        ``origin`` [N, 3]."""
        n = depth.shape[0]
        x, y, z = self.grid_shape
        volume = x * y * z
        rays = torch.einsum("nij,pj->npi", camera, self.pixel_directions)  # [N, P, 3]
        d = depth.float().clamp(max=self.max_range)  # [N, P]
        along = torch.cat([d[..., None] * self.fractions, d[..., None]], -1)  # [N, P, S + 1]
        points = origin[:, None, None] + along[..., None] * rays[:, :, None]  # [N, P, S + 1, 3]
        scaled = (points - self.grid_low) / self.voxel_size
        cell = torch.floor(scaled).long()
        inside = ((cell >= 0) & (cell < torch.tensor([x, y, z], device=cell.device))).all(-1)
        env = torch.arange(n, device=d.device)[:, None, None] * (5 * volume)
        voxel = (cell[..., 0] * y + cell[..., 1]) * z + cell[..., 2] + env  # [N, P, S + 1] flat (feature 0)
        hit = inside[..., -1] & (d < self.max_range)  # [N, P]: a pixel's end point is a return
        free_voxel = voxel[..., :-1][inside[..., :-1]] + volume
        hit_voxel = voxel[..., -1][hit]
        offset = (scaled[..., -1, :] - cell[..., -1, :] - 0.5)[hit]  # [hits, 3] in voxels
        ones = torch.ones(free_voxel.numel() + hit_voxel.numel(), device=depth.device)
        index = torch.cat([free_voxel, hit_voxel, *(hit_voxel + (2 + axis) * volume for axis in range(3))])
        weight = torch.cat([ones, *offset.unbind(-1)])
        sums = torch.zeros(n * 5 * volume, device=depth.device).scatter_add_(0, index, weight)
        return sums.view(n, 5, x, y, z)

    def forward(self, depth: Tensor, up: Tensor) -> Tensor:
        lead = depth.shape[:-2]
        with torch.no_grad():
            image = self.lift(depth.reshape(-1, *depth.shape[-2:]), up.reshape(-1, 3))
        return self.project(self.convs(image).flatten(1)).reshape(*lead, -1)
