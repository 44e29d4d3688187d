"""How well a world model reconstructs and predicts: the paper's Fig. 9 metrics and the map scores of issue 4.

:func:`score_world_model` takes held-out sequences [B, L] (keys of ``WorldModel.loss``; each row one env's
consecutive entries, episodes separated by ``is_first``) and filters each row from its start, resetting at every
episode start, the way a deployed model runs: so the model has seen everything the true visibility map (which
accumulates over the episode) holds. It reports, for the posterior (scored on the steps at least ``context``
entries into their episode) and for open-loop prior rollouts of ``k = 1 .. horizon`` steps from the posterior of
such a step (the recorded actions; starts every ``stride`` steps where the episode lasts the horizon):

- occupancy inside visible voxels (threshold 0.5): precision, recall, F1, IoU (micro-averaged), and the
  threshold-free average precision of the occupancy logits (the area under the precision-recall curve; a
  model whose logits sit near the threshold flips F1 from one update to the next, not its ranking);
- visibility: accuracy and IoU;
- velocity error norm (m/s) and up-vector cosine similarity of the sensory decoder;
- depth mean absolute error (m) where a depth decoder exists;

and how far ahead the prior foresees an episode's end (:func:`termination_foresight`: the predicted termination
probability and reward at each termination from k steps before it, against the ordinary rollouts' predictions);
and the same map scores for trivial predictors, so that a number means something: all-free occupancy (F1 0), the
best constant maps, and the last observed frame's true maps (the previous step's for the posterior, the last
context step's for the prior; a strong reference, since the maps change little per step: the ceiling). Where the
sequences hold the classical references of :mod:`mad.sim.fusion` (depth hits fused with the true poses, with and
without a ground plane), the posterior scores them too (``reference/...``), and per level beside the previous
step's true map (``reference_occupancy_f1_by_level``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from mad.models.rssm import State, index
from mad.models.world_model import UP, VELOCITY, WorldModel

MAPS = ("occupancy", "visibility")
REFERENCES = ("fusion", "fusion_no_ground")  # reference occupancy maps a held-out set may hold (mad.sim.fusion)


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


def average_precision(score: Tensor, target: Tensor, mask: Tensor) -> float:
    """Average precision of ranking the elements of ``score`` where ``mask`` by decreasing score against the bool
    ``target`` (all the same shape): the mean, over the positives, of the precision among the elements ranked at
    or above each (ties ranked in index order); 0.0 without a positive."""
    order = torch.argsort(score[mask], descending=True, stable=True)
    hits = target[mask][order].double()
    if hits.sum() == 0:
        return 0.0
    precision = hits.cumsum(0) / torch.arange(1, hits.numel() + 1, dtype=torch.float64, device=hits.device)
    return float((precision * hits).sum() / hits.sum())


def _decoded_scores(model: WorldModel, out: dict[str, Tensor], truth: dict[str, Tensor]) -> dict:
    """Scores of the heads' predictions ``out`` (:meth:`WorldModel.decode`) against ``truth`` ([N, ...])."""
    scores = {}
    if "occupancy" in out:
        scores.update(map_scores(out["occupancy"] > 0, out["visibility"] > 0, truth["occupancy"], truth["visibility"]))
        scores["occupancy_average_precision"] = average_precision(
            out["occupancy"], truth["occupancy"], truth["visibility"]
        )
    if "sensory" in out:
        sensory = torch.zeros_like(truth["proprioception"])
        sensory[..., model.sensory_dims] = out["sensory"]
        velocity, up = sensory[..., VELOCITY], sensory[..., UP]
        scores["velocity_error"] = (velocity - truth["proprioception"][..., VELOCITY]).norm(dim=-1).mean().item()
        scores["up_cosine"] = torch.cosine_similarity(up, truth["proprioception"][..., UP], dim=-1).mean().item()
    if "depth" in out:
        scores["depth_mae"] = (out["depth"] - truth["depth"]).abs().mean().item()
    return scores


def _baselines(truth: dict[str, Tensor], last: dict[str, Tensor]) -> dict:
    """Trivial predictors of the true maps ``truth`` [N, V]: all free (and the occupied fraction of the visible
    voxels: the average precision an uninformative ranking gets on average); the best constant maps (each voxel
    set where it is set in most of the scored frames: fitted on the truth itself, so optimistic); the maps
    ``last`` [N, V] (the last observed frame of each scored step)."""
    occupancy, visibility = truth["occupancy"], truth["visibility"]
    free = map_scores(torch.zeros_like(occupancy), visibility, occupancy, visibility)
    seen = visibility.float()
    constant_occupancy = (occupancy.float() * seen).sum(0) > 0.5 * seen.sum(0)  # [V]: occupied in most views
    constant_visibility = seen.mean(0) > 0.5
    constant = map_scores(
        constant_occupancy.expand_as(occupancy), constant_visibility.expand_as(visibility), occupancy, visibility
    )
    previous = map_scores(last["occupancy"], last["visibility"], occupancy, visibility)
    return {
        "occupied_fraction": (occupancy & visibility).sum().item() / max(1, visibility.sum().item()),
        "all_free_occupancy_f1": free["occupancy_f1"],
        "constant_occupancy_f1": constant["occupancy_f1"],
        "constant_visibility_iou": constant["visibility_iou"],
        "last_frame_occupancy_f1": previous["occupancy_f1"],
        "last_frame_visibility_iou": previous["visibility_iou"],
    }


def _f1_by_level(occupancy: Tensor, truth: dict[str, Tensor], model: WorldModel) -> list[float]:
    """Occupancy F1 inside visible voxels per grid level, lowest first (where the ground or obstacles are)."""
    levels = model.spaces.grid_shape[2]
    level = torch.arange(occupancy.shape[-1], device=occupancy.device) % levels
    out = []
    for z in range(levels):
        pick = level == z
        scores = map_scores(
            occupancy[:, pick], truth["visibility"][:, pick], truth["occupancy"][:, pick], truth["visibility"][:, pick]
        )
        out.append(scores["occupancy_f1"])
    return out


def steps_into_episode(is_first: Tensor) -> Tensor:
    """Entries since the last episode start [B, L] (0 at an ``is_first`` entry; a row's first entry counts as a
    start)."""
    since = torch.zeros(is_first.shape, dtype=torch.long, device=is_first.device)
    for t in range(1, is_first.shape[1]):
        since[:, t] = torch.where(is_first[:, t], 0, since[:, t - 1] + 1)
    return since


def rollout_starts(is_first: Tensor, context: int, horizon: int, stride: int) -> tuple[Tensor, Tensor]:
    """(rows, steps) of the prior-rollout starts: steps at least ``context - 1`` entries into their episode whose
    next ``horizon`` entries stay in it, every ``stride``-th such step of each episode."""
    since = steps_into_episode(is_first)
    length = is_first.shape[1]
    ends = torch.zeros_like(is_first)  # entries followed by an episode start within the horizon
    for k in range(1, horizon + 1):
        ends[:, : length - k] |= is_first[:, k:]
    ends[:, length - horizon :] = True
    valid = (since >= context - 1) & ~ends & ((since - (context - 1)) % stride == 0)
    return valid.nonzero(as_tuple=True)


@torch.no_grad()
def score_world_model(
    model: WorldModel, sequences: dict[str, Tensor], context: int = 4, horizon: int = 16, stride: int = 8
) -> dict:
    """``{"posterior": {...}, "prior": [{"k": 1, ...}, ...], "counts": {...}}`` on sequences [B, L]."""
    if context < 1 or horizon < 1 or stride < 1:
        raise ValueError(f"context, horizon and stride must be >= 1, got {context}, {horizon}, {stride}")
    was_training = model.training
    model.eval()
    try:
        posterior, _ = model.observe(sequences, sample=False)
        is_first = sequences["is_first"].clone()
        is_first[:, 0] = True
        scored = steps_into_episode(is_first) >= context  # [B, L]
        rows, steps = scored.nonzero(as_tuple=True)
        if rows.numel() == 0:
            raise ValueError(f"no step is {context} entries into an episode; collect longer sequences")
        truth = {key: value[rows, steps] for key, value in sequences.items()}
        decoded = model.decode(posterior.feature[rows, steps])
        result = {"posterior": _decoded_scores(model, decoded, truth)}
        maps = MAPS if "occupancy" in decoded else ()  # baselines only where the model predicts maps
        last = {key: sequences[key][rows, steps - 1] for key in maps}
        if last:
            result["posterior"].update({f"baseline/{k}": v for k, v in _baselines(truth, last).items()})
            result["posterior_occupancy_f1_by_level"] = _f1_by_level(decoded["occupancy"] > 0, truth, model)
            references = {name: truth[name] for name in sequences if name not in decoded and name in REFERENCES}
            for name, occupancy in references.items():
                scores = map_scores(occupancy, truth["visibility"], truth["occupancy"], truth["visibility"])
                result["posterior"].update(
                    {f"reference/{name}_{k}": scores[f"occupancy_{k}"] for k in ("precision", "recall", "f1")}
                )
            references["last_frame"] = last["occupancy"]
            result["reference_occupancy_f1_by_level"] = {
                name: _f1_by_level(occupancy, truth, model) for name, occupancy in references.items()
            }
        start_rows, start_steps = rollout_starts(is_first, context, horizon, stride)
        result["counts"] = {"scored_steps": int(rows.numel()), "rollouts": int(start_rows.numel())}
        if start_rows.numel() == 0:
            raise ValueError(f"no episode lasts {context} + {horizon} entries; collect longer sequences")
        offsets = torch.arange(1, horizon + 1, device=start_steps.device)
        future = start_steps[:, None] + offsets  # [R, K]
        start = index(posterior, (start_rows, start_steps))
        imagined = model.rssm.imagine(start, sequences["action"][start_rows[:, None], future], sample=False)
        last = {key: sequences[key][start_rows, start_steps] for key in maps}
        rollout, elsewhere = [], []  # elsewhere: the termination probabilities of these rollouts, per k [R]
        for k in range(1, horizon + 1):
            truth = {key: value[start_rows, future[:, k - 1]] for key, value in sequences.items()}
            predicted = model.decode(imagined.feature[:, k - 1])
            elsewhere.append(1.0 - predicted["continuation"])
            scores = _decoded_scores(model, predicted, truth)
            if last:
                scores.update({f"baseline/{n}": v for n, v in _baselines(truth, last).items()})
            rollout.append({"k": k, **scores})
        result["prior"] = rollout
        result["termination"] = termination_foresight(
            model, sequences, posterior, is_first, context, horizon, elsewhere
        )
        return result
    finally:
        model.train(was_training)


def termination_foresight(
    model: WorldModel,
    sequences: dict[str, Tensor],
    posterior: State,
    is_first: Tensor,
    context: int,
    horizon: int,
    elsewhere: list[Tensor],
) -> dict:
    """Whether imagination sees a crash coming (what an actor trained in it must learn to avoid): for every
    termination (``continuation`` false) of ``sequences`` [B, L] and k = 1 .. ``horizon``, the prior rolled k steps
    on the recorded actions from the posterior k steps before it (a start at least ``context - 1`` entries into the
    episode, as the ordinary rollouts), read at the terminal entry. Per k: the terminations scored, the mean
    predicted termination probability (1 - continuation) there and ``elsewhere[k - 1]``'s (the ordinary rollouts,
    none of which end within the horizon), the AUC of the two (0.5: no foresight, 1: every termination ranked
    above every ordinary step) and the mean predicted and true reward at the terminations. The result's
    ``posterior`` entry: the same for the posterior's own reading of the terminal entry (which sees the final
    observation) against its reading of the non-terminal entries."""
    since = steps_into_episode(is_first)
    rows, ends = (~sequences["continuation"].bool()).nonzero(as_tuple=True)
    if rows.numel() == 0:
        return {"terminations": 0, "posterior": {}, "prior": []}
    heads = ("continuation", "reward")
    own = model.decode(posterior.feature[rows, ends], heads)
    ordinary = sequences["continuation"].bool() & (since >= context - 1)
    own_elsewhere = 1.0 - model.decode(posterior.feature[ordinary], ("continuation",))["continuation"]
    result = {
        "terminations": int(rows.numel()),
        "posterior": _termination_scores(own, sequences["reward"][rows, ends], own_elsewhere),
        "prior": [],
    }
    offsets = torch.arange(1, horizon + 1, device=ends.device)
    k = offsets.repeat(rows.numel())  # every (termination, k) pair [N K]
    rows, ends = rows.repeat_interleave(horizon), ends.repeat_interleave(horizon)
    keep = since[rows, ends] - k >= context - 1  # the start lies in the episode, context - 1 entries into it
    rows, ends, k = rows[keep], ends[keep], k[keep]
    if rows.numel() == 0:
        return result
    starts = ends - k
    future = (starts[:, None] + offsets).clamp_max(is_first.shape[1] - 1)  # [M, K] (read only up to the end)
    actions = sequences["action"][rows[:, None], future]
    imagined = model.rssm.imagine(index(posterior, (rows, starts)), actions, sample=False)
    at_end = model.decode(imagined.feature[torch.arange(rows.numel(), device=rows.device), k - 1], heads)
    for step in range(1, horizon + 1):
        pick = k == step
        if pick.any():
            picked = {name: value[pick] for name, value in at_end.items()}
            scores = _termination_scores(picked, sequences["reward"][rows[pick], ends[pick]], elsewhere[step - 1])
            result["prior"].append({"k": step, "terminations": int(pick.sum()), **scores})
    return result


def _termination_scores(decoded: dict[str, Tensor], true_reward: Tensor, elsewhere: Tensor) -> dict:
    """The predictions ``decoded`` (continuation probability, reward [N]) at N terminations, beside the termination
    probabilities ``elsewhere`` [R] of ordinary steps."""
    probability = 1.0 - decoded["continuation"].float()
    scores = {"predicted_termination": probability.mean().item()}
    scores["predicted_termination_elsewhere"] = elsewhere.float().mean().item()
    scores["auc"] = ranking_auc(probability, elsewhere.float())
    if "reward" in decoded:
        scores["predicted_reward"] = decoded["reward"].float().mean().item()
    scores["true_reward"] = true_reward.float().mean().item()
    return scores


def ranking_auc(positive: Tensor, negative: Tensor) -> float:
    """The probability that a random ``positive`` score exceeds a random ``negative`` one, ties counting half (the
    area under the ROC curve: the Mann-Whitney U statistic from average ranks); NaN without both kinds."""
    if positive.numel() == 0 or negative.numel() == 0:
        return float("nan")
    _, inverse, counts = torch.unique(torch.cat([positive, negative]).double(), return_inverse=True, return_counts=True)
    average_rank = counts.cumsum(0).double() - (counts.double() - 1.0) / 2.0  # 1-based, shared by ties
    p, n = positive.numel(), negative.numel()
    return float((average_rank[inverse[:p]].sum() - p * (p + 1) / 2) / (p * n))


def episode_windows(sequences: dict[str, Tensor], length: int) -> dict[str, Tensor]:
    """The first ``length`` entries of every episode in ``sequences`` [B, L] that lasts that long: windows
    [W, length] that start at an episode start (so nothing in their maps predates the window)."""
    is_first = sequences["is_first"].clone()
    is_first[:, 0] = True
    rows, steps = rollout_starts(is_first, 1, length - 1, stride=1 << 30)
    if rows.numel() == 0:
        raise ValueError(f"no episode lasts {length} entries; collect longer sequences")
    span = steps[:, None] + torch.arange(length, device=steps.device)
    return {key: value[rows[:, None], span] for key, value in sequences.items()}
