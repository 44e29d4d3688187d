"""Reconstruction scoring: episode bookkeeping against brute force, and scores of predictors with known answers."""

from __future__ import annotations

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mad.models.reconstruction import (
    average_precision,
    episode_windows,
    map_scores,
    rollout_starts,
    steps_into_episode,
)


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
