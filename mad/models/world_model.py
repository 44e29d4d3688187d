"""The MAD world model (paper section III-B.2) and its variants, with the loss of paper eq. (8)-(11).

Inputs per step: the depth image and the 9-d sensory vector ``[v_tar, v, up]`` (local frame), the previous action
(normalised to [-1, 1]). Targets per step: the occupancy and visibility maps (``target="grids"``, MAD) or the depth
image (``target="depth"``, the vanilla DreamerV3 baseline), the sensory vector, reward and continuation flag.

Loss (summed over voxels / pixels / dimensions, averaged over batch and time)::

    L = recon + 0.5 max(1, KL[sg(q) || p]) + 0.1 max(1, KL[q || sg(p)])
    recon = g [BCE(occ_hat, occ) on visible voxels + BCE(vis_hat, vis)] + s symlog-MSE(sensory)
            + two-hot CE(reward) + BCE(continue)          (free bits per sample and step)

with the grid and sensory weights g = ``grid_scale``, s = ``sensory_scale`` (1 in the paper); the logged terms
include their weights.

Open-loop term (``open_loop_weight`` > 0; PlaNet's overshooting on the low-dimensional heads, not in DreamerV3 or
the paper): from the posterior at every ``open_loop_stride``-th step the prior is rolled ``open_loop_horizon`` steps
on the actions taken, and its sensory, reward and continuation predictions are scored like the reconstruction.
Why: the one-step KL can sit inside the free bits without using the action (a command moves the thrust by ~9 % per
step through the actuation lag, and a collective-thrust command does not show in the sensory vector at all).
Measured: lower held-out open-loop velocity errors, no larger action-response gains (docs/agents.md).

Variants (one switch each, :class:`WorldModelConfig`): the reconstruction ``target``; ``sensory_encoder`` off
(depth-only input); ``sensory_decoder`` on ``attached`` or ``detached`` (h, z) (the paper's reconstruction study);
``task_agnostic`` (no reward decoder and the target-directed velocity neither input nor target: the recipe for
MAD-PPO / MAD-SHAC); ``depth_decoder="detached"`` for pictures only; ``encoder="lifted"`` (not in the paper):
the depth frame is first placed in the robocentric grid with the known camera geometry and the attitude the
sensory up vector gives (``networks.LiftedDepthEncoder``), then encoded in plan view, instead of a CNN on the
perspective image.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mad.config import ConfigError, check_choice, check_range
from mad.models.distributions import TwoHot, categorical_kl, free_bits_kl, symexp, symlog
from mad.models.networks import (
    MLP,
    ConvGridDecoder,
    DenseGridDecoder,
    DepthDecoder,
    DepthEncoder,
    LiftedDepthEncoder,
)
from mad.models.precision import PRECISIONS, autocast
from mad.models.rssm import RSSM, State, index
from mad.sim.camera import Camera, CameraConfig
from mad.sim.frames import DEG, euler_to_matrix

TARGET_VELOCITY = slice(0, 3)  # of the 9-d sensory vector [v_tar, v, up]
VELOCITY = slice(3, 6)
UP = slice(6, 9)
HEADS = ("occupancy", "visibility", "depth", "sensory", "reward", "continuation")
OPEN_LOOP_HEADS = ("sensory", "reward", "continuation")
OBSERVE_KEYS = ("depth", "proprioception", "action", "is_first")  # the batch keys WorldModel.observe reads


@dataclass
class WorldModelConfig:
    target: str = "grids"  # reconstruction target: "grids" (MAD: occupancy + visibility) or "depth" (DreamerV3)
    sensory_encoder: bool = True  # encode the sensory vector (off: depth-only input)
    sensory_decoder: str = "attached"  # "attached" / "detached" (h, z) input, or "off"
    task_agnostic: bool = False  # no reward decoder; target velocity neither model input nor target (MAD-PPO/SHAC)
    depth_decoder: str = "off"  # with target=grids: "off" or "detached" (visualisation only)
    deter: int = 256  # GRU state size
    groups: int = 16  # categorical latents ...
    classes: int = 16  # ... of this many classes each
    units: int = 256  # hidden units of the MLPs
    layers: int = 2  # hidden layers of the heads
    grid_head: str = "dense"  # occupancy / visibility decoder: "dense" (one MLP per map) or "conv" (plan-view deconv)
    grid_units: int = 256  # hidden units of the dense grid heads
    grid_channels: int = 32  # last hidden-stage channels of the conv grid head (doubling per coarser stage)
    grid_stages: int = 2  # transposed-convolution stages of the conv grid head
    cnn_channels: int = 16  # first conv stage width (doubles per stage)
    cnn_stages: int = 3
    embed: int = 256  # depth feature size
    sensory_embed: int = 64
    encoder: str = "cnn"  # depth encoder: "cnn" on the image (DreamerV3), or "lifted" into the grid first
    precision: str = "float32"  # the loss's forward passes: float32, bfloat16 (autocast) or auto (mad.models.precision)
    unimix: float = 0.01
    reward_bins: int = 255
    kl_dynamics: float = 0.5
    kl_representation: float = 0.1
    free_bits: float = 1.0
    recon_scale: float = 1.0
    grid_scale: float = 1.0  # weight of the occupancy and visibility terms (4,000 voxels each) in the reconstruction
    sensory_scale: float = 1.0  # weight of the sensory term inside the reconstruction (grid terms sum 8,000 voxels)
    occupancy_positive_weight: float = 1.0  # BCE weight of occupied (visible) voxels; 1 = paper eq. (10)
    occupancy_level_weights: tuple[float, ...] = ()  # per grid level (ground up), times the positive weight; (): 1
    termination_weight: float = 1.0  # weight of the entries that end an episode in the reward and continuation losses
    open_loop_weight: float = 0.0  # weight of the open-loop prior's sensory / reward / continuation loss; 0: off
    open_loop_horizon: int = 16  # prior steps rolled from each start
    open_loop_stride: int = 4  # steps between the posterior states the open-loop rollouts start from
    lr: float = 1e-4
    eps: float = 1e-8
    grad_clip: float = 1000.0

    def __post_init__(self) -> None:
        check_choice("model.target", self.target, ("grids", "depth"))
        check_choice("model.sensory_decoder", self.sensory_decoder, ("attached", "detached", "off"))
        check_choice("model.depth_decoder", self.depth_decoder, ("off", "detached"))
        check_choice("model.grid_head", self.grid_head, ("dense", "conv"))
        check_choice("model.encoder", self.encoder, ("cnn", "lifted"))
        check_choice("model.precision", self.precision, PRECISIONS)
        for name in (
            "deter", "groups", "classes", "units", "grid_units", "grid_channels", "cnn_channels", "embed",
            "sensory_embed",
        ):  # fmt: skip
            check_range(f"model.{name}", getattr(self, name), 1, 1 << 16)
        check_range("model.layers", self.layers, 0, 16)
        check_range("model.cnn_stages", self.cnn_stages, 1, 6)
        check_range("model.grid_stages", self.grid_stages, 1, 6)
        check_range("model.unimix", self.unimix, 0.0, 1.0)
        check_range("model.reward_bins", self.reward_bins, 2, 4096)
        for name in (
            "kl_dynamics", "kl_representation", "free_bits", "recon_scale", "grid_scale", "sensory_scale",
            "occupancy_positive_weight", "termination_weight", "open_loop_weight",
        ):  # fmt: skip
            check_range(f"model.{name}", getattr(self, name), 0.0, 1e4)
        for i, level_weight in enumerate(self.occupancy_level_weights):
            check_range(f"model.occupancy_level_weights[{i}]", level_weight, 0.0, 1e4)
        check_range("model.open_loop_horizon", self.open_loop_horizon, 1, 1024)
        check_range("model.open_loop_stride", self.open_loop_stride, 1, 1024)
        check_range("model.lr", self.lr, 1e-8, 1.0)
        check_range("model.eps", self.eps, 0.0, 1.0)
        check_range("model.grad_clip", self.grad_clip, 1e-6, 1e9)
        if self.target == "depth" and self.depth_decoder != "off":
            raise ConfigError("model.depth_decoder must be off with model.target=depth (depth is the main target)")

    @property
    def sensory_dims(self) -> list[int]:
        """Indices of the 9-d sensory vector the model sees and reconstructs."""
        return list(range(3, 9)) if self.task_agnostic else list(range(9))


@dataclass(frozen=True)
class Spaces:
    """What the model is built for: image size and range, sensory and action sizes, grid shape (X, Y, Z)."""

    height: int = 18
    width: int = 32
    max_range: float = 5.0
    sensory: int = 9
    actions: int = 3
    grid_shape: tuple[int, int, int] = (20, 20, 10)
    hfov_deg: float = 87.0  # camera geometry and grid placement: what the lifted encoder needs (model.encoder)
    vfov_deg: float = 58.0
    mount_offset: tuple[float, float, float] = (0.2, 0.0, 0.05)
    mount_pitch_deg: float = 0.0
    grid_low: tuple[float, float, float] = (-3.0, -4.0, -2.0)
    voxel_size: float = 0.4

    def __post_init__(self) -> None:
        object.__setattr__(self, "grid_shape", tuple(int(n) for n in self.grid_shape))
        for name in ("mount_offset", "grid_low"):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))

    @property
    def n_voxels(self) -> int:
        return math.prod(self.grid_shape)


class WorldModel(nn.Module):
    def __init__(self, cfg: WorldModelConfig, spaces: Spaces = Spaces()):
        super().__init__()
        self.cfg, self.spaces = cfg, spaces
        levels = spaces.grid_shape[2]
        if cfg.occupancy_level_weights and len(cfg.occupancy_level_weights) != levels:
            raise ConfigError(
                f"model.occupancy_level_weights has {len(cfg.occupancy_level_weights)} entries; the grid has "
                f"{levels} levels (give one weight per level, ground up, or none)"
            )
        self.sensory_dims = cfg.sensory_dims
        n_sensory = len(self.sensory_dims)
        self.image_encoder = (
            lifted_encoder(spaces, cfg.cnn_channels, cfg.grid_stages, cfg.embed)
            if cfg.encoder == "lifted"
            else DepthEncoder(
                spaces.height, spaces.width, spaces.max_range, cfg.cnn_channels, cfg.cnn_stages, cfg.embed
            )
        )
        embed = cfg.embed
        self.sensory_encoder = None
        if cfg.sensory_encoder:
            self.sensory_encoder = MLP(n_sensory, 0, cfg.sensory_embed, 2)
            embed += cfg.sensory_embed
        self.rssm = RSSM(embed, spaces.actions, cfg.deter, cfg.groups, cfg.classes, cfg.units, cfg.unimix)
        feature = self.rssm.feature_size
        grids = cfg.target == "grids"
        self.grid_head: nn.Module | None = None  # logits [..., 2 (occupancy, visibility), V]
        if grids and cfg.grid_head == "dense":
            self.grid_head = DenseGridDecoder(feature, spaces.grid_shape, 2, cfg.grid_units, cfg.layers)
        elif grids:
            self.grid_head = ConvGridDecoder(feature, spaces.grid_shape, 2, cfg.grid_channels, cfg.grid_stages)
        has_depth = cfg.target == "depth" or cfg.depth_decoder == "detached"
        self.depth_head = (
            DepthDecoder(feature, spaces.height, spaces.width, cfg.cnn_channels, cfg.cnn_stages) if has_depth else None
        )
        self.sensory_head = MLP(feature, n_sensory, cfg.units, cfg.layers) if cfg.sensory_decoder != "off" else None
        self.reward_head = None if cfg.task_agnostic else MLP(feature, cfg.reward_bins, cfg.units, cfg.layers)
        self.continuation_head = MLP(feature, 1, cfg.units, cfg.layers)
        if self.reward_head is not None:  # DreamerV3: zero-initialised output layers of the reward head
            nn.init.zeros_(self.reward_head[-1].weight)
            nn.init.zeros_(self.reward_head[-1].bias)
        self.two_hot = TwoHot(cfg.reward_bins)

    # --------------------------------------------------------------------------------------------- forward
    def encode(self, depth: Tensor, sensory: Tensor) -> Tensor:
        """Observation embedding [..., E] from depth [..., H, W] (m) and the 9-d sensory vector [..., 9] (the lifted
        encoder also reads its up vector: the attitude that places the frame in the grid)."""
        x = self.image_encoder(depth, sensory[..., UP]) if self.cfg.encoder == "lifted" else self.image_encoder(depth)
        if self.sensory_encoder is not None:
            x = torch.cat([x, self.sensory_encoder(symlog(sensory[..., self.sensory_dims]))], -1)
        return x

    def observe(self, batch: dict[str, Tensor], state: State | None = None, sample: bool = True):
        """(posteriors, priors) [B, T] of a batch of sequences (keys of :meth:`loss`)."""
        embed = self.encode(batch["depth"], batch["proprioception"])
        return self.rssm.observe(embed, batch["action"], batch["is_first"], state, sample)

    def heads(self, feature: Tensor, names: Collection[str] = HEADS) -> dict[str, Tensor]:
        """Raw outputs of the heads in ``names`` (those that exist) for features [..., F]: ``occupancy`` /
        ``visibility`` logits [..., V], ``depth`` (normalised by the range) [..., H, W], ``sensory`` (symlog)
        [..., S], ``reward`` two-hot logits, ``continuation`` logit; detached heads read ``feature.detach()``."""
        cfg = self.cfg
        detached = feature.detach()
        out = {}
        if self.grid_head is not None and {"occupancy", "visibility"} & set(names):
            out["occupancy"], out["visibility"] = self.grid_head(feature).unbind(-2)
        if self.depth_head is not None and "depth" in names:
            out["depth"] = self.depth_head(feature if cfg.target == "depth" else detached)
        if self.sensory_head is not None and "sensory" in names:
            out["sensory"] = self.sensory_head(detached if cfg.sensory_decoder == "detached" else feature)
        if self.reward_head is not None and "reward" in names:
            out["reward"] = self.reward_head(feature)
        if "continuation" in names:
            out["continuation"] = self.continuation_head(feature)[..., 0]
        return out

    def decode(self, feature: Tensor, names: Collection[str] = HEADS) -> dict[str, Tensor]:
        """Predictions of the heads in ``names`` from features [..., F]: ``occupancy`` / ``visibility`` logits
        [..., V], ``depth`` [..., H, W] (m), ``sensory`` [..., S] (the model's sensory dims), ``reward`` (mean) and
        ``continuation`` (probability), where the heads exist."""
        out = self.heads(feature, names)
        if "depth" in out:
            out["depth"] = out["depth"] * self.spaces.max_range
        if "sensory" in out:
            out["sensory"] = symexp(out["sensory"])
        if "reward" in out:
            out["reward"] = self.two_hot.mean(out["reward"])
        if "continuation" in out:
            out["continuation"] = torch.sigmoid(out["continuation"])
        return out

    # ------------------------------------------------------------------------------------------------ loss
    def _occupancy_positive_weight(self, device: torch.device, dtype: torch.dtype) -> Tensor:
        """BCE weight of an occupied voxel: ``occupancy_positive_weight``, times its level's entry of
        ``occupancy_level_weights`` where given ([V] then, in the grid's C order: the level is the fastest index)."""
        weight = torch.tensor(self.cfg.occupancy_positive_weight, device=device, dtype=dtype)
        if not self.cfg.occupancy_level_weights:
            return weight
        levels = torch.tensor(self.cfg.occupancy_level_weights, device=device, dtype=dtype)
        return weight * levels.repeat(self.spaces.n_voxels // levels.numel())

    def loss(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor], State]:
        """Paper eq. (8)-(11) on a batch of sequences [B, T, ...]: ``depth`` (m), ``proprioception`` [.., 9],
        ``action`` (previous action, normalised), ``reward``, ``continuation`` (0 after a termination),
        ``is_first`` (bool), and with target=grids ``occupancy`` / ``visibility`` (bool [B, T, V]).

        Returns (total loss, every term and KL value averaged over batch and time, posteriors)."""
        cfg = self.cfg
        with autocast(cfg.precision, batch["depth"].device.type):
            posterior, prior = self.observe(batch)
            out = self.heads(posterior.feature)
        posterior, prior = posterior.float(), prior.float()  # the loss terms in float32
        out = {name: value.float() for name, value in out.items()}
        dtype = posterior.deter.dtype
        terms: dict[str, Tensor] = {}
        if "occupancy" in out:
            visible = batch["visibility"].to(dtype)
            weight = self._occupancy_positive_weight(visible.device, dtype)
            occupancy_bce = F.binary_cross_entropy_with_logits(
                out["occupancy"], batch["occupancy"].to(dtype), reduction="none", pos_weight=weight
            )
            visibility_bce = F.binary_cross_entropy_with_logits(out["visibility"], visible, reduction="none")
            terms["occupancy"] = cfg.grid_scale * (occupancy_bce * visible).sum(-1)  # only voxels seen so far (eq. 10)
            terms["visibility"] = cfg.grid_scale * visibility_bce.sum(-1)
        if "depth" in out:
            terms["depth"] = (out["depth"] - batch["depth"] / self.spaces.max_range).square().sum((-2, -1))
        terms.update(self._low_dimensional_losses(out, batch))
        recon = sum(terms.values())
        post_probs, prior_probs = self.rssm.probs(posterior.logits), self.rssm.probs(prior.logits)
        kl_dynamics = categorical_kl(post_probs.detach(), prior_probs)
        kl_representation = categorical_kl(post_probs, prior_probs.detach())
        terms["dynamics"] = free_bits_kl(kl_dynamics, cfg.free_bits)
        terms["representation"] = free_bits_kl(kl_representation, cfg.free_bits)
        total = (
            cfg.recon_scale * recon
            + cfg.kl_dynamics * terms["dynamics"]
            + cfg.kl_representation * terms["representation"]
        ).mean()
        if cfg.open_loop_weight > 0:
            open_loop = self.open_loop_loss(posterior, batch)
            total = total + cfg.open_loop_weight * open_loop
            terms["open_loop"] = open_loop
        metrics = {f"loss/{name}": value.mean().detach() for name, value in terms.items()}
        metrics["loss/total"] = total.detach()
        metrics["kl"] = kl_dynamics.mean().detach()
        metrics["posterior_entropy"] = -(post_probs * post_probs.log()).sum((-2, -1)).mean().detach()
        return total, metrics, posterior

    def _low_dimensional_losses(self, out: dict[str, Tensor], batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """Sensory (scaled symlog squared error), reward (two-hot) and continuation (BCE) losses [...] of head
        outputs ``out`` against the same-shaped entries of ``batch``; the reward and continuation losses of an entry
        that ends its episode (continuation 0) count ``termination_weight`` times."""
        terms = {}
        if "sensory" in out:
            target = symlog(batch["proprioception"][..., self.sensory_dims])
            terms["sensory"] = self.cfg.sensory_scale * (out["sensory"] - target).square().sum(-1)
        continuation = batch["continuation"].to(out["continuation"].dtype)
        weight = 1.0 + (self.cfg.termination_weight - 1.0) * (1.0 - continuation)  # [...]
        if "reward" in out:
            terms["reward"] = weight * self.two_hot.loss(out["reward"], batch["reward"])
        terms["continuation"] = weight * F.binary_cross_entropy_with_logits(
            out["continuation"], continuation, reduction="none"
        )
        return terms

    def open_loop_loss(self, posterior: State, batch: dict[str, Tensor], sample: bool = True) -> Tensor:
        """Mean sensory + reward + continuation loss of the prior rolled open-loop on the actions taken from the
        posteriors [B, T] at steps 0, stride, 2 stride, ...; a predicted step counts while it lies inside the
        window and its episode (no ``is_first`` since the start)."""
        cfg = self.cfg
        steps = batch["is_first"].shape[1]
        starts = torch.arange(0, steps - 1, cfg.open_loop_stride, device=batch["is_first"].device)  # [S]
        start = index(posterior, (slice(None), starts))  # [B, S]
        state = State(start.deter.flatten(0, 1), start.stoch.flatten(0, 1), start.logits.flatten(0, 1))
        valid = torch.ones_like(batch["is_first"][:, starts])  # [B, S]
        total, count = 0.0, 0.0
        for k in range(1, cfg.open_loop_horizon + 1):
            t = starts + k
            inside = t < steps
            if not inside.any():
                break
            t = t.clamp(max=steps - 1)
            valid = valid & inside & ~batch["is_first"][:, t]
            target = {name: batch[name][:, t].flatten(0, 1) for name in ("proprioception", "reward", "continuation")}
            state = self.rssm.img_step(state, batch["action"][:, t].flatten(0, 1), sample)
            losses = self._low_dimensional_losses(self.heads(state.feature, OPEN_LOOP_HEADS), target)
            mask = valid.flatten().to(state.deter.dtype)
            total = total + (sum(losses.values()) * mask).sum()
            count = count + mask.sum()
        return total / torch.clamp(torch.as_tensor(count, dtype=state.deter.dtype), min=1.0)

    def parameter_counts(self) -> dict[str, int]:
        """Parameters per component and in total."""
        counts = {
            name: sum(p.numel() for p in module.parameters())
            for name, module in self.named_children()
            if module is not None and any(True for _ in module.parameters())
        }
        counts["total"] = sum(p.numel() for p in self.parameters())
        return counts


def lifted_encoder(spaces: Spaces, channels: int, stages: int, out: int) -> LiftedDepthEncoder:
    """The lifted depth encoder for the camera and grid of ``spaces`` (nominal mount: no jitter)."""
    camera = Camera(
        CameraConfig(
            height=spaces.height,
            width=spaces.width,
            hfov_deg=spaces.hfov_deg,
            vfov_deg=spaces.vfov_deg,
            max_range=spaces.max_range,
            mount_offset=spaces.mount_offset,
            mount_pitch_deg=spaces.mount_pitch_deg,
        )
    )
    zero = torch.tensor(0.0)
    mount = euler_to_matrix(zero, torch.tensor(spaces.mount_pitch_deg * DEG), zero)
    return LiftedDepthEncoder(
        camera.pixel_directions, camera.mount_offset, mount, spaces.max_range, spaces.grid_low, spaces.voxel_size,
        spaces.grid_shape, channels, stages, out,
    )  # fmt: skip
