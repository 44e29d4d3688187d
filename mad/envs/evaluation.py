"""Scoring a policy on navigation episodes: success, collision, time-out rates, speeds, paths (``mad eval``, and
the validation flights of a training run, which is why it sits below the algorithms).

Every env flies exactly one episode (``n_envs = episodes``): counting the first ``N`` episodes to end would
over-sample the short ones (early collisions). Envs whose episode has ended keep stepping until all are done,
but nothing after their first episode is counted.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tqdm import tqdm

from mad.envs.curriculum import CurriculumConfig
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.envs.policies import Policy
from mad.sim import tensors
from mad.sim.scene import Scene

OUTCOMES = ("success", "collision", "time_out", "out_of_arena")


@dataclass
class Flights:
    """What :func:`fly_episodes` returns: per-episode records (the env's ``info["episode"]`` fields, [episodes]),
    each episode's positions from its start to its end ([steps + 1, 3] each) and the episodes' scenes (row per
    episode, at time 0)."""

    records: dict[str, torch.Tensor]
    paths: list[torch.Tensor]
    scene: Scene


def evaluate_policy(
    env_cfg: NavigationConfig,
    policy: Callable[[NavigationEnv], Policy],
    episodes: int,
    progress: bool | None = None,
) -> dict[str, float]:
    """Fly ``episodes`` episodes (one per env, seed ``env_cfg.seed``) with the policy built by ``policy(env)``.

    Returns the rates of each outcome (they sum to 1), the mean episode return and reward per step (returns
    favour long episodes: under the ``arrival`` rule a success ends one early), mean and peak speed (m/s; peak =
    the largest over all episodes, mean of the per-episode peaks as ``peak_speed_mean``), path length (m),
    distance to the target when the episode ended (m) and episode time (s) over all episodes, and completion time
    (s; the first arrival at the target) of the successful ones (NaN if none), and the smallest gap kept between
    the drone sphere and any obstacle (m; the smallest over the episodes and the mean of each episode's). The
    same config, seed and policy give the same scores: the global torch RNG is seeded for the duration. A training
    curriculum is off: the episodes are the configured task's."""
    return episode_scores(fly_episodes(env_cfg, policy, episodes, progress).records)


def fly_episodes(
    env_cfg: NavigationConfig,
    policy: Callable[[NavigationEnv], Policy],
    episodes: int,
    progress: bool | None = None,
) -> Flights:
    """The flights behind :func:`evaluate_policy`: one episode per env, seeded the same way."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ValueError(f"episodes must be a positive integer, got {episodes!r}")
    with torch.random.fork_rng(devices=[]):  # the policy's own draws (e.g. sampled latents) are seeded too
        torch.manual_seed(env_cfg.seed)
        env = NavigationEnv(dataclasses.replace(env_cfg, n_envs=episodes, curriculum=CurriculumConfig()))
        return _fly(env, policy, episodes, progress)


def _fly(env: NavigationEnv, policy: Callable[[NavigationEnv], Policy], episodes: int, progress: bool | None):
    act = policy(env)
    obs = env.reset()
    scene = tensors.clone(env.scene)
    is_first = torch.ones(episodes, dtype=torch.bool, device=env.device)
    counted = torch.zeros(episodes, dtype=torch.bool, device=env.device)
    records: dict[str, torch.Tensor] = {}
    positions = [env.state.position.detach().clone()]  # per step [episodes, 3]
    lengths = torch.zeros(episodes, dtype=torch.long, device=env.device)
    limit = env.max_episode_steps + 1
    with torch.no_grad():
        for _ in tqdm(range(limit), desc="eval", unit="step", disable=(None if progress is None else not progress)):
            obs, _, terminated, truncated, info = env.step(act({**obs, "is_first": is_first}))
            is_first = terminated | truncated
            positions.append(info["final_state"].position.detach().clone())
            lengths += ~counted
            if "episode" in info:
                episode = info["episode"]
                fresh = episode["done"] & ~counted
                for key, value in episode.items():
                    if key != "done":
                        records.setdefault(key, torch.zeros(episodes, device=env.device, dtype=torch.float32))
                        records[key] = torch.where(fresh, value.float(), records[key])
                counted |= fresh
            if counted.all():
                break
    if not counted.all():
        raise RuntimeError(f"{int((~counted).sum())} episodes did not end within {limit} steps (episode_time)")
    flown = torch.stack(positions, 1)  # [episodes, steps + 1, 3]
    paths = [flown[i, : int(lengths[i]) + 1].cpu() for i in range(episodes)]
    return Flights(records, paths, scene)


def episode_scores(records: dict[str, torch.Tensor]) -> dict[str, float]:
    """The scores of :func:`evaluate_policy` from per-episode records [episodes] (the env's ``info["episode"]``
    fields: outcome flags, return, length, mean and peak speed, path length, final distance, time, arrival time)."""
    success = records["success"].bool()
    out = {"episodes": float(success.numel())}
    out.update({f"{name}_rate": float(records[name].mean()) for name in OUTCOMES})
    out["return"] = float(records["return"].mean())
    out["reward_per_step"] = float((records["return"] / records["length"].clamp_min(1)).mean())
    out["mean_speed"] = float(records["mean_speed"].mean())
    out["peak_speed"] = float(records["peak_speed"].max())
    out["peak_speed_mean"] = float(records["peak_speed"].mean())
    out["path_length"] = float(records["path_length"].mean())
    out["final_distance"] = float(records["final_distance"].mean())
    out["episode_time"] = float(records["time"].mean())
    out["completion_time"] = float(records["arrival_time"][success].mean()) if success.any() else float("nan")
    if "min_clearance" in records:  # the smallest gap between the drone sphere and an obstacle (m; < 0: a hit)
        out["min_clearance"] = float(records["min_clearance"].min())
        out["min_clearance_mean"] = float(records["min_clearance"].mean())
    return out
