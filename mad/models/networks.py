"""Building blocks: MLPs with layer norm, the depth CNN encoder and its transposed-convolution decoder.

DreamerV3 style: every hidden layer is ``Linear -> LayerNorm -> SiLU`` (convolutions: ``Conv -> GroupNorm(1) ->
SiLU``, a layer norm over channels and pixels), no biases before a norm.
"""

from __future__ import annotations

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
