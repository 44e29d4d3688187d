"""How well a world model reconstructs and predicts: the paper's Fig. 9 metrics and the map scores of issue 4.

:func:`score_world_model` takes evaluation windows [B, L] (keys of ``WorldModel.loss``, each window inside one
episode) and reports, for the posterior (filtered over the whole window, scored on steps ``context ..``) and for
open-loop prior rollouts of ``k = 1 .. horizon`` steps after a ``context``-step posterior (real actions):

- occupancy inside visible voxels (threshold 0.5): precision, recall, F1, IoU (micro-averaged);
- visibility: accuracy and IoU;
- velocity error norm (m/s) and up-vector cosine similarity of the sensory decoder;
- depth mean absolute error (m) where a depth decoder exists;

and the same map scores for trivial predictors, so that a number means something: all-free occupancy (F1 0), the
best constant maps, and the last observed frame's true maps (the previous step's for the posterior, the last
context step's for the prior; a strong reference, since the maps change little per step).
"""

from __future__ import annotations

import torch
from torch import Tensor

from mad.models.rssm import index
from mad.models.world_model import UP, VELOCITY, WorldModel


def map_scores(occupancy: Tensor, visibility: Tensor, true_occupancy: Tensor, true_visibility: Tensor) -> dict:
    """Scores of predicted bool maps against the truth (all [..., V]); occupancy is scored on truly visible
    voxels only."""
    seen = true_visibility
    tp = (occupancy & true_occupancy & seen).sum().item()
    fp = (occupancy & ~true_occupancy & seen).sum().item()
    fn = (~occupancy & true_occupancy & seen).sum().item()
    both = (visibility & true_visibility).sum().item()
    either = (visibility | true_visibility).sum().item()
    return {
        "occupancy_precision": tp / (tp + fp) if tp + fp else 0.0,
        "occupancy_recall": tp / (tp + fn) if tp + fn else 0.0,
        "occupancy_f1": 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else 1.0,
        "occupancy_iou": tp / (tp + fp + fn) if tp + fp + fn else 1.0,
        "visibility_accuracy": (visibility == true_visibility).float().mean().item(),
        "visibility_iou": both / either if either else 1.0,
    }


def _decoded_scores(model: WorldModel, feature: Tensor, batch: dict[str, Tensor], steps: slice) -> dict:
    out = model.decode(feature)
    truth = {key: value[:, steps] for key, value in batch.items()}
    scores = {}
    if "occupancy" in out:
        scores.update(map_scores(out["occupancy"] > 0, out["visibility"] > 0, truth["occupancy"], truth["visibility"]))
    if "sensory" in out:
        sensory = torch.zeros_like(truth["proprioception"])
        sensory[..., model.sensory_dims] = out["sensory"]
        velocity, up = sensory[..., VELOCITY], sensory[..., UP]
        scores["velocity_error"] = (velocity - truth["proprioception"][..., VELOCITY]).norm(dim=-1).mean().item()
        scores["up_cosine"] = torch.cosine_similarity(up, truth["proprioception"][..., UP], dim=-1).mean().item()
    if "depth" in out:
        scores["depth_mae"] = (out["depth"] - truth["depth"]).abs().mean().item()
    return scores


def _baselines(batch: dict[str, Tensor], last: Tensor, steps: slice) -> dict:
    """Trivial predictors of the maps at ``steps``: all free; the best constant maps (each voxel set where it is
    set in most of the scored frames: fitted on the truth itself, so optimistic); the maps at ``last`` (one
    index per target step: the last observed frame)."""
    occupancy, visibility = batch["occupancy"][:, steps], batch["visibility"][:, steps]
    free = map_scores(torch.zeros_like(occupancy), visibility, occupancy, visibility)
    frames = occupancy.flatten(0, -2)
    seen = visibility.flatten(0, -2).float()
    constant_occupancy = (frames.float() * seen).sum(0) > 0.5 * seen.sum(0)  # [V]: occupied in most views
    constant_visibility = seen.mean(0) > 0.5
    constant = map_scores(
        constant_occupancy.expand_as(occupancy), constant_visibility.expand_as(visibility), occupancy, visibility
    )
    previous = map_scores(batch["occupancy"][:, last], batch["visibility"][:, last], occupancy, visibility)
    return {
        "all_free_occupancy_f1": free["occupancy_f1"],
        "constant_occupancy_f1": constant["occupancy_f1"],
        "constant_visibility_iou": constant["visibility_iou"],
        "last_frame_occupancy_f1": previous["occupancy_f1"],
        "last_frame_visibility_iou": previous["visibility_iou"],
    }


@torch.no_grad()
def score_world_model(model: WorldModel, batch: dict[str, Tensor], context: int = 4, horizon: int = 16) -> dict:
    """``{"posterior": {...}, "prior": [{"k": 1, ...}, ...]}`` on windows [B, L] with L >= context + horizon."""
    length = batch["depth"].shape[1]
    if length < context + horizon or context < 1:
        raise ValueError(f"windows of {length} steps are too short for context {context} + horizon {horizon}")
    was_training = model.training
    model.eval()
    try:
        posterior, _ = model.observe(batch, sample=False)
        steps = slice(context, length)
        result = {
            "posterior": {
                **_decoded_scores(model, posterior.feature[:, steps], batch, steps),
                **{
                    f"baseline/{k}": v
                    for k, v in _baselines(batch, torch.arange(context - 1, length - 1), steps).items()
                },
            }
        }
        start = index(posterior, (slice(None), context - 1))
        imagined = model.rssm.imagine(start, batch["action"][:, context : context + horizon], sample=False)
        rollout = []
        for k in range(1, horizon + 1):
            target = slice(context + k - 1, context + k)
            scores = _decoded_scores(model, imagined.feature[:, k - 1 : k], batch, target)
            scores.update(
                {f"baseline/{n}": v for n, v in _baselines(batch, torch.tensor([context - 1]), target).items()}
            )
            rollout.append({"k": k, **scores})
        result["prior"] = rollout
        return result
    finally:
        model.train(was_training)
