"""EpisodeStats: the per-step reward-term means and the finished-episode means a training record logs."""

import torch

from mad.algos.run import EPISODE_KEYS, EpisodeStats


def _episode(returns: list[float]) -> dict[str, torch.Tensor]:
    """An env's record: the episodes that ended with ``returns``, and two rows of unfinished ones (ignored)."""
    k = len(returns)
    record = {key: torch.zeros(k + 2) for key in EPISODE_KEYS}
    record["return"] = torch.tensor([*returns, 100.0, -100.0])
    record["success"] = torch.tensor([True] + [False] * (k - 1) + [True, True])
    record["done"] = torch.tensor([True] * k + [False, False])
    return record


def test_reward_terms_are_averaged_per_env_step():
    stats = EpisodeStats()
    stats.add({"reward_terms": {"velocity": torch.tensor([-1.0, -3.0]), "exit": torch.tensor([0.0, -1.0])}})
    stats.add({"reward_terms": {"velocity": torch.tensor([-2.0, 2.0], requires_grad=True), "exit": torch.zeros(2)}})
    out = stats.pop()
    assert out == {"reward/velocity": -1.0, "reward/exit": -0.25}  # no episode ended: no episode keys
    assert stats.pop() == {}


def test_episode_means_cover_every_episode_since_the_last_pop():
    stats = EpisodeStats()
    stats.add({"episode": _episode([1.0, 2.0]), "reward_terms": {"survival": torch.full((4,), 0.3)}})
    stats.add({})
    stats.add({"episode": _episode([6.0])})
    out = stats.pop()
    assert out["episode/return"] == 3.0 and out["episode/count"] == 3.0
    assert abs(out["episode/success"] - 2 / 3) < 1e-6
    assert abs(out["reward/survival"] - 0.3) < 1e-6
    assert set(out) == {f"episode/{key}" for key in EPISODE_KEYS} | {"episode/count", "reward/survival"}
