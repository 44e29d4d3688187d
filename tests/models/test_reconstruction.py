"""Reconstruction scoring: episode bookkeeping against brute force, scores of predictors with known answers, and the
termination foresight against a step-by-step rollout."""

from __future__ import annotations

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mad.models.reconstruction import (
    average_precision,
    episode_windows,
    map_scores,
    ranking_auc,
    rollout_starts,
    steps_into_episode,
    termination_foresight,
)
from mad.models.rssm import index
from mad.models.world_model import Spaces, WorldModel, WorldModelConfig


def _brute_since(is_first):
    out = torch.zeros(is_first.shape, dtype=torch.long)
    for b in range(is_first.shape[0]):
        start = 0
        for t in range(is_first.shape[1]):
            if t == 0 or is_first[b, t]:
                start = t
            out[b, t] = t - start
    return out


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 40), st.integers(1, 5), st.integers(1, 8), st.integers(1, 6))
def test_episode_bookkeeping_matches_brute_force(seed, length, context, horizon, stride):
    g = torch.Generator().manual_seed(seed)
    is_first = torch.rand(3, length, generator=g) < 0.15
    is_first[:, 0] = True
    assert torch.equal(steps_into_episode(is_first), _brute_since(is_first))
    since = _brute_since(is_first)
    expected = []
    for b in range(3):
        for t in range(length):
            inside = t + horizon < length and not is_first[b, t + 1 : t + horizon + 1].any()
            if since[b, t] >= context - 1 and inside and (since[b, t] - (context - 1)) % stride == 0:
                expected.append((b, t))
    rows, steps = rollout_starts(is_first, context, horizon, stride)
    assert list(zip(rows.tolist(), steps.tolist(), strict=True)) == expected


def test_episode_windows_start_at_episode_starts():
    is_first = torch.zeros(2, 12, dtype=torch.bool)
    is_first[0, 5] = True  # row 0: episodes [0, 5) and [5, 12); row 1: one episode [0, 12)
    sequences = {"is_first": is_first, "value": torch.arange(24).view(2, 12)}
    windows = episode_windows(sequences, 6)
    assert windows["value"].tolist() == [[5, 6, 7, 8, 9, 10], [12, 13, 14, 15, 16, 17]]


def test_map_scores_known_answers():
    truth_occupancy = torch.tensor([True, True, False, False, True])
    visible = torch.tensor([True, True, True, True, False])  # the last voxel is not scored for occupancy
    predicted = torch.tensor([True, False, True, False, False])
    scores = map_scores(predicted, visible, truth_occupancy, visible)
    # visible: tp 1 (v0), fn 1 (v1), fp 1 (v2)
    assert scores["occupancy_precision"] == 0.5 and scores["occupancy_recall"] == 0.5
    assert scores["occupancy_f1"] == 0.5 and abs(scores["occupancy_iou"] - 1 / 3) < 1e-12
    assert scores["visibility_iou"] == 1.0 and scores["visibility_accuracy"] == 1.0
    perfect = map_scores(truth_occupancy, visible, truth_occupancy, visible)
    assert perfect["occupancy_f1"] == 1.0


def test_average_precision_known_answers():
    score = torch.tensor([0.9, 0.8, 0.7, 0.6, 5.0])
    target = torch.tensor([True, False, True, False, True])
    mask = torch.tensor([True, True, True, True, False])  # the masked-out top score does not count
    assert abs(average_precision(score, target, mask) - (1 / 1 + 2 / 3) / 2) < 1e-12
    assert average_precision(-score, target, mask) == (1 / 2 + 2 / 4) / 2  # reversed ranking
    assert average_precision(score, ~mask & target, mask) == 0.0  # no positive inside the mask


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 40))
def test_average_precision_matches_brute_force(seed, n):
    """Against the definition: for each positive, the fraction of positives among the elements ranked at or
    above it; a ranking that puts every positive first scores 1."""
    g = torch.Generator().manual_seed(seed)
    score = torch.randn(n, generator=g)
    target, mask = torch.rand(n, generator=g) < 0.4, torch.rand(n, generator=g) < 0.8
    kept = [(float(score[i]), bool(target[i])) for i in range(n) if mask[i]]
    ranked = sorted(kept, key=lambda pair: -pair[0])
    precisions = [sum(t for _, t in ranked[: k + 1]) / (k + 1) for k, (_, t) in enumerate(ranked) if t]
    expected = sum(precisions) / len(precisions) if precisions else 0.0
    assert abs(average_precision(score, target, mask) - expected) < 1e-9
    if target[mask].any():
        assert average_precision(target.double() + 0.01 * score, target, mask) == 1.0


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 30), st.integers(1, 30), st.integers(1, 6))
def test_ranking_auc_matches_every_pair(seed, n_positive, n_negative, levels):
    g = torch.Generator().manual_seed(seed)
    positive = torch.randint(levels, (n_positive,), generator=g).float()  # few levels: many ties
    negative = torch.randint(levels, (n_negative,), generator=g).float()
    pairs = [1.0 if p > n else 0.5 if p == n else 0.0 for p in positive.tolist() for n in negative.tolist()]
    assert abs(ranking_auc(positive, negative) - sum(pairs) / len(pairs)) < 1e-9


def test_ranking_auc_known_answers():
    assert ranking_auc(torch.tensor([2.0, 3.0]), torch.tensor([0.0, 1.0])) == 1.0
    assert ranking_auc(torch.tensor([0.0]), torch.tensor([1.0, 2.0])) == 0.0
    assert ranking_auc(torch.tensor([1.0]), torch.tensor([1.0])) == 0.5
    assert ranking_auc(torch.tensor([]), torch.tensor([1.0])) != ranking_auc(torch.tensor([]), torch.tensor([1.0]))


def test_termination_foresight_reads_each_termination_from_k_steps_before():
    """Two rows: row 0 ends an episode at entry 9 (the next starts at 10 and ends at 17), row 1 never ends. The
    prior's reading at a termination equals a rollout of ``img_step`` on the recorded actions from the posterior
    k steps before it; a termination counts for k while the start lies ``context - 1`` entries into its episode."""
    torch.manual_seed(0)
    spaces = Spaces(height=18, width=32, grid_shape=(4, 6, 5))
    cfg = WorldModelConfig(deter=16, groups=4, classes=4, units=16, layers=1, cnn_channels=4, embed=16)
    model = WorldModel(cfg, spaces).eval()
    b, length, context, horizon = 2, 20, 3, 6
    sequences = {
        "depth": 5 * torch.rand(b, length, spaces.height, spaces.width),
        "proprioception": torch.randn(b, length, 9),
        "action": 2 * torch.rand(b, length, 3) - 1,
        "reward": torch.randn(b, length),
        "continuation": torch.ones(b, length, dtype=torch.bool),
        "is_first": torch.zeros(b, length, dtype=torch.bool),
    }
    sequences["is_first"][:, 0] = True
    sequences["continuation"][0, [9, 17]] = False
    sequences["is_first"][0, [10, 18]] = True
    with torch.no_grad():
        posterior, _ = model.observe(sequences, sample=False)
        elsewhere = [torch.rand(7) for _ in range(horizon)]
        result = termination_foresight(model, sequences, posterior, sequences["is_first"], context, horizon, elsewhere)
        assert result["terminations"] == 2
        # entry 9 is 9 entries into its episode: starts 9 - k >= 2 for k <= 6 (all); entry 17 is 7 in: k <= 5
        assert [row["terminations"] for row in result["prior"]] == [2, 2, 2, 2, 2, 1]
        for row in result["prior"]:
            k, expected = row["k"], []
            for end in (9, 17) if row["k"] <= 5 else (9,):
                state = index(posterior, (torch.tensor([0]), torch.tensor([end - k])))
                for step in range(end - k + 1, end + 1):
                    state = model.rssm.img_step(state, sequences["action"][0:1, step], sample=False)
                expected.append(1 - model.decode(state.feature, ("continuation",))["continuation"].item())
            assert abs(row["predicted_termination"] - sum(expected) / len(expected)) < 1e-5, (k, row)
            assert abs(row["predicted_termination_elsewhere"] - elsewhere[k - 1].mean().item()) < 1e-6
            assert abs(row["true_reward"] - sequences["reward"][0, [9, 17][: len(expected)]].mean().item()) < 1e-6
            assert 0.0 <= row["auc"] <= 1.0 and "predicted_reward" in row
        own = model.decode(posterior.feature[0, [9, 17]], ("continuation",))["continuation"]
        assert abs(result["posterior"]["predicted_termination"] - (1 - own).mean().item()) < 1e-6
        sequences["continuation"][:] = True
        none = termination_foresight(model, sequences, posterior, sequences["is_first"], context, horizon, elsewhere)
        assert none == {"terminations": 0, "posterior": {}, "prior": []}
