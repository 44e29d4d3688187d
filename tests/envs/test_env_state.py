"""``NavigationEnv.state_dict``: an env restored from a checkpoint mid-flight steps exactly as the original goes on.

The oracle is the original env itself: both take the same random actions through crashes, exits, time-outs and
resets (one-second episodes), under every option that keeps per-env state (the exact and the anchor visibility
history, moving walkers, the reference maps, a curriculum that decides every few episodes, the sync-free and the
differentiable step); every observation, reward, flag and episode record must match bit for bit.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from mad.envs.curriculum import CurriculumConfig
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.sim import tensors
from mad.sim.camera import CameraConfig
from mad.sim.gridmap import GridConfig
from mad.sim.scene import SceneConfig
from mad.utils.checkpoint import load_checkpoint, save_checkpoint

CURRICULUM = CurriculumConfig(enabled=True, window=4, raise_above=0.3, lower_below=0.0)
CASES = {
    "exact history, curriculum": {"curriculum": CURRICULUM},
    "anchor history, walkers, reference maps": {
        "grid": GridConfig(backend="torch", history="anchors"),
        "scene": SceneConfig(walkers=2, side_walls=True, side_margin=0.0),
        "reference_maps": True,
    },
    "sync-free, walkers, curriculum": {"sync_free": True, "scene": SceneConfig(walkers=2), "curriculum": CURRICULUM},
    "differentiable": {"differentiable": True},
}


def _config(**kwargs) -> NavigationConfig:
    base = {"n_envs": 5, "seed": 7, "camera": CameraConfig(height=9, width=16), "grid_maps": True, "episode_time": 1.0}
    return NavigationConfig(**{**base, **kwargs})


def _flat(tree) -> list[torch.Tensor]:
    """Every tensor of a step's output (dicts by key, dataclasses such as the final state by field)."""
    if isinstance(tree, torch.Tensor):
        return [tree.detach()]
    if dataclasses.is_dataclass(tree):
        return _flat(tensors.state(tree))
    if isinstance(tree, dict):
        return [t for key in sorted(tree) for t in _flat(tree[key])]
    if isinstance(tree, tuple):
        return [t for item in tree for t in _flat(item)]
    raise TypeError(type(tree))


@pytest.mark.parametrize("case", list(CASES))
def test_a_restored_env_steps_as_the_original_goes_on(tmp_path, case):
    cfg = _config(**CASES[case])
    original = NavigationEnv(cfg)
    original.reset()
    generator = torch.Generator().manual_seed(1)
    low, high = original.action_low, original.action_high
    actions = [low + (high - low) * torch.rand(cfg.n_envs, 3, generator=generator) for _ in range(100)]
    for action in actions[:45]:
        original.step(action)
    path = save_checkpoint(tmp_path / "env.pt", {"kind": "env", "env": original.state_dict()})

    restored = NavigationEnv(cfg)  # a fresh env, reset to other episodes than the original runs
    restored.reset()
    restored.load_state_dict(load_checkpoint(path)["env"])
    episodes_ended = 0
    for step, action in enumerate(actions[45:], start=45):
        expected, got = original.step(action), restored.step(action)
        for x, y in zip(_flat(expected), _flat(got), strict=True):  # (NaN: the arrival time of no arrival)
            torch.testing.assert_close(y, x, rtol=0, atol=0, equal_nan=True, msg=f"step {step}")
        if "episode" in expected[4]:
            episodes_ended += int(expected[4]["episode"]["done"].sum())
    assert episodes_ended >= cfg.n_envs  # (the check went through resets)


def test_an_env_refuses_the_state_of_another_size():
    env = NavigationEnv(_config(grid_maps=False))
    env.reset()
    state = env.state_dict()
    other = NavigationEnv(_config(grid_maps=False, n_envs=3))
    with pytest.raises(ValueError, match="5 envs, this env 3"):
        other.load_state_dict(state)
