"""Building blocks: MLPs with layer norm, the depth CNN encoder and its transposed-convolution decoder, the dense
and 3-D transposed-convolution grid-map decoders.

DreamerV3 style: every hidden layer is ``Linear -> LayerNorm -> SiLU`` (convolutions: ``Conv -> GroupNorm(1) ->
SiLU``, a layer norm over channels and pixels), no biases before a norm.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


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
        logits = self.ups(image).view(-1, self.maps, z, x, y).permute(0, 1, 3, 4, 2)  # [N, maps, X, Y, Z]
        return logits.reshape(*lead, self.maps, n)
