"""The sync-free env step (``env.sync_free``, the choice on GPUs): no host read in a step, resets included, nor in
the collector's step around it; the same flights as the culled step until episodes end."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from mad.algos.collect import Collector
from mad.algos.replay import Replay
from mad.config import ConfigError
from mad.envs.curriculum import CurriculumConfig
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.sim.camera import CameraConfig
from mad.sim.gridmap import GridConfig
from mad.sim.scene import SceneConfig
from mad.utils.host_sync import HostSyncCounter

CAMERA = CameraConfig(height=9, width=16)


def _config(history: str = "exact", **kwargs) -> NavigationConfig:
    return NavigationConfig(
        n_envs=6,
        seed=4,
        camera=CAMERA,
        grid_maps=True,
        grid=GridConfig(backend="torch", history=history),
        episode_time=1.0,
        **kwargs,
    )


def _actions(env: NavigationEnv, steps: int, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    low, high = env.action_low, env.action_high
    return [low + (high - low) * torch.rand(env.n_envs, 3, generator=g) for _ in range(steps)]


@pytest.mark.parametrize("history", ["exact", "anchors"])
def test_a_sync_free_step_reads_nothing_on_the_host(history):
    """Random flights through resets (crashes, exits, time-outs, a curriculum deciding every 4 episodes, moving
    walkers and side walls in the scene): not one operation that reads a device value, in any step."""
    scene = SceneConfig(side_margin=0.0, side_walls=True, walkers=2)
    curriculum = CurriculumConfig(enabled=True, window=4, raise_above=0.0, lower_below=0.0)
    env = NavigationEnv(_config(history, sync_free=True, scene=scene, curriculum=curriculum))
    env.reset()
    ended = torch.zeros((), dtype=torch.long)
    for action in _actions(env, 45):
        with HostSyncCounter() as syncs:
            _, _, terminated, truncated, info = env.step(action)
            ended = ended + (terminated | truncated).sum()
        assert syncs.total == 0, syncs.counts
        assert info["episode"]["done"].equal(terminated | truncated)
    assert int(ended) >= 6  # every env restarted at least once on average
    assert env.curriculum.difficulty > 0.0
    culled = NavigationEnv(_config(history, sync_free=False, scene=scene, curriculum=curriculum))  # the control
    culled.reset()
    with HostSyncCounter() as syncs:
        culled.step(_actions(culled, 1)[0])
    assert syncs.counts["nonzero"] >= 1


def test_the_collector_step_reads_nothing_on_the_host():
    """The Dreamers' collection step: policy, env step, replay writes (first entries of new episodes included)
    and the episode statistics."""
    env = NavigationEnv(_config(sync_free=True))
    replay = Replay(600, env.n_envs, (CAMERA.height, CAMERA.width), 9, 3, env.grid.n_voxels)
    actions = iter(_actions(env, 40))
    collector = Collector(env, replay, lambda obs: next(actions))
    for _ in range(40):
        with HostSyncCounter() as syncs:
            collector.step()
        assert syncs.total == 0, syncs.counts
    stats = collector.pop_stats()
    assert stats["episode/count"] >= 6
    assert int(replay.count.sum()) == 6 + 40 * 6 + stats["episode/count"]  # starts, steps, new episodes' starts
    is_first = replay.data["is_first"][:, : int(replay.count.min())]
    assert int(is_first.sum()) == 6 + stats["episode/count"]


def test_sync_free_flights_match_the_culled_ones_until_an_episode_ends():
    """Before any reset the two steps fly the same episodes: the same states, rewards and occupancy maps, depth
    within the culled renderer's rounding (see tests/sim/test_camera.py) and visibility maps built from it."""
    envs = {free: NavigationEnv(dataclasses.replace(_config(), episode_time=2.0, sync_free=free)) for free in (0, 1)}
    observations = {free: env.reset() for free, env in envs.items()}
    assert all(torch.equal(observations[0][key], observations[1][key]) for key in ("proprioception", "occupancy"))
    compared = 0
    for action in _actions(envs[0], 40, seed=3):
        hover = torch.tensor([0.0, 0.0, 9.81]).expand(6, 3) + 0.3 * (action - action.mean(0))
        out = {free: env.step(hover) for free, env in envs.items()}
        if (out[0][2] | out[0][3]).any():
            break
        (obs, reward, *_), (free_obs, free_reward, *_) = out[0], out[1]
        assert torch.equal(reward, free_reward)
        for key in ("proprioception", "privileged", "occupancy"):
            assert torch.equal(obs[key], free_obs[key]), key
        torch.testing.assert_close(obs["depth"], free_obs["depth"], atol=2e-3, rtol=0)
        assert (obs["visibility"] != free_obs["visibility"]).float().mean() < 1e-3
        compared += 1
    assert compared >= 20  # the comparison covered a flight


def test_reference_maps_cannot_be_sync_free():
    with pytest.raises(ConfigError, match=r"env\.sync_free=true cannot build env\.reference_maps"):
        _config(sync_free=True, reference_maps=True)
    assert not NavigationEnv(_config(reference_maps=True)).sync_free  # auto: off on the CPU


@pytest.mark.parametrize("sync_free", [False, True])
def test_a_non_finite_action_is_refused(sync_free):
    env = NavigationEnv(_config(sync_free=sync_free))
    env.reset()
    action = _actions(env, 1)[0]
    action[2, 1] = float("nan")
    with pytest.raises((ValueError, RuntimeError), match="action contains NaN or inf"):
        env.step(action)


@pytest.mark.parametrize("algo", ["ppo", "mad-ppo", "dreamer", "mad-dreamer"])
def test_the_learners_collection_steps_read_nothing_on_the_host(algo, tmp_path):
    """Acting (the policies' sampling, the MAD posterior's latent draws) and storing, with a sync-free env."""
    from mad.algos.registry import ALGORITHMS
    from mad.config import load_config

    algorithm = ALGORITHMS[algo]
    cfg = load_config(algorithm.config, f"{algorithm.presets}/tiny", ["env.sync_free=true"])
    trainer = algorithm.trainer(cfg, tmp_path / "run")
    collect = trainer.collect if hasattr(trainer, "collect") else trainer.collector.step
    collect()
    with HostSyncCounter() as syncs:
        collect()
    assert syncs.total == 0, syncs.counts
