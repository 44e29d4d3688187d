"""The imagined-rollout figure (paper Fig. 7 style): depth, OGM and VGM of the open-loop prior prediction, the
posterior reconstruction and the ground truth over one held-out sequence.

Columns are the steps after a ``context``-step posterior; the prior row is imagined from the last context state
with the recorded actions only. Maps are drawn as a top-down view of a band of levels around the drone's own
(``BAND`` metres below to above it, where the obstacles it can hit are): the highest class in each column of the
band among unknown (white), visible free (green), occupied unseen (grey) and occupied visible (purple), with the
occupancy of a prediction taken where the model's occupancy and visibility are both above 0.5 for "visible".
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from mad.eval.plots import save_figure
from mad.models.rssm import index
from mad.models.world_model import WorldModel

BAND = (-0.4, 0.8)  # m, local z: the levels drawn in the top-down map view
_COLORS = ("#ffffff", "#8fd68f", "#c4c4c4", "#6a2c9e")
_LABELS = ("unknown", "visible, free", "occupied, not seen", "occupied, visible")


def _classes(occupancy: np.ndarray, visibility: np.ndarray, shape, z_centres: np.ndarray) -> np.ndarray:
    """Top-down class image [X, Y] of maps [V] over the levels whose centres lie in BAND."""
    occupancy, visibility = occupancy.reshape(shape), visibility.reshape(shape)
    band = (z_centres >= BAND[0]) & (z_centres < BAND[1])
    classes = np.zeros(shape, dtype=np.int8)
    classes[visibility & ~occupancy] = 1
    classes[occupancy & ~visibility] = 2
    classes[occupancy & visibility] = 3
    return classes[:, :, band].max(2)


@torch.no_grad()
def imagination_figure(
    model: WorldModel,
    window: dict[str, torch.Tensor],
    grid_shape,
    z_centres: np.ndarray,
    out_png: str | Path,
    context: int = 4,
    columns: int = 8,
    dpi: int = 110,
) -> Path:
    """Draw one window [1, L] (keys of ``WorldModel.loss``) and write ``out_png``."""
    length = window["depth"].shape[1]
    horizon = length - context
    posterior, _ = model.observe(window, sample=False)
    start = index(posterior, (slice(None), context - 1))
    prior = model.rssm.imagine(start, window["action"][:, context:], sample=False)
    decoded = {
        "prior": model.decode(prior.feature),
        "posterior": model.decode(posterior.feature[:, context:]),
    }
    truth = {key: value[:, context:] for key, value in window.items()}
    steps = np.unique(np.linspace(0, horizon - 1, min(columns, horizon)).round().astype(int))
    has_depth = "depth" in decoded["prior"]
    has_maps = "occupancy" in decoded["prior"]
    rows = []
    for name in ("prior", "posterior", "truth"):
        source = truth if name == "truth" else decoded[name]
        if name == "truth" or has_depth:
            rows.append((f"depth, {name}", "depth", source))
        if has_maps or name == "truth":
            rows.append((f"maps, {name}", "maps", source))
    fig, axes = plt.subplots(len(rows), len(steps), figsize=(1.9 * len(steps), 1.75 * len(rows)), squeeze=False)
    from matplotlib.colors import BoundaryNorm, ListedColormap

    cmap, norm = ListedColormap(_COLORS), BoundaryNorm(np.arange(5) - 0.5, 4)
    max_range = model.spaces.max_range
    for r, (label, kind, source) in enumerate(rows):
        for c, step in enumerate(steps):
            ax = axes[r, c]
            ax.set_xticks([])
            ax.set_yticks([])
            if kind == "depth":
                ax.imshow(source["depth"][0, step].cpu().numpy(), cmap="viridis_r", vmin=0, vmax=max_range)
            else:
                is_truth = source is truth
                occupancy = source["occupancy"][0, step].cpu().numpy()
                visibility = source["visibility"][0, step].cpu().numpy()
                if not is_truth:
                    occupancy, visibility = occupancy > 0, visibility > 0  # logits
                image = _classes(occupancy.astype(bool), visibility.astype(bool), grid_shape, z_centres)
                # x forward drawn upward, y left drawn leftward
                ax.imshow(image[::-1, ::-1], cmap=cmap, norm=norm, interpolation="nearest")
            if r == 0:
                ax.set_title(f"t + {step + 1}", fontsize=8)
            if c == 0:
                ax.set_ylabel(label, fontsize=8)
    handles = [plt.Rectangle((0, 0), 1, 1, facecolor=color, edgecolor="0.5") for color in _COLORS]
    fig.legend(handles, _LABELS, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(
        f"open-loop prior after a {context}-step context vs posterior vs truth (maps: top-down, local z in "
        f"[{BAND[0]}, {BAND[1]}) m, forward up)",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0.05, 1, 0.95))
    return save_figure(fig, out_png, dpi)


def training_curves_figure(records: list[dict], out_png: str | Path, dpi: int = 110) -> Path:
    """Learning curves of a ``mad train-wm`` run from its ``metrics.jsonl`` records: posterior occupancy F1 and
    visibility IoU over env steps beside their trivial baselines, and the open-loop prior scores against the
    rollout length k at the last evaluation."""
    evals = [r for r in records if "eval/posterior/occupancy_f1" in r]
    if not evals:
        raise ValueError("the run has no evaluation records yet (see eval_every)")
    steps = np.array([r["step"] for r in evals])
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4))
    for key, color in (("occupancy_f1", "#6a2c9e"), ("visibility_iou", "#2e8b57")):
        left.plot(steps, [r[f"eval/posterior/{key}"] for r in evals], color=color, label=f"posterior {key}")
    for key, color, label in (
        ("constant_visibility_iou", "#2e8b57", "best constant map, visibility IoU"),
        ("constant_occupancy_f1", "#6a2c9e", "best constant map, occupancy F1"),
    ):
        left.plot(steps, [r[f"eval/posterior/baseline/{key}"] for r in evals], ":", color=color, label=label)
    left.set_xlabel("env steps")
    left.set_ylim(0, 1)
    left.set_title("held-out reconstruction during training")
    left.legend(fontsize=8, loc="lower right")
    left.grid(alpha=0.3)
    last = evals[-1]
    ks = sorted({int(k.split("/")[1][len("prior_k") :]) for k in last if k.startswith("eval/prior_k")})
    for key, color in (("occupancy_f1", "#6a2c9e"), ("visibility_iou", "#2e8b57")):
        right.plot(ks, [last[f"eval/prior_k{k}/{key}"] for k in ks], "o-", color=color, label=f"prior {key}")
        right.plot(
            ks,
            [last[f"eval/prior_k{k}/baseline/last_frame_{key}"] for k in ks],
            "x--",
            color=color,
            label=f"last context frame, {key}",
        )
    right.set_xlabel("open-loop steps k after a 4-step context")
    right.set_ylim(0, 1)
    right.set_title(f"imagination at {int(last['step'])} env steps")
    right.legend(fontsize=8, loc="lower left")
    right.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, out_png, dpi)
