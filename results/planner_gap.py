"""How far an agent's actions are from the privileged planner's in the agent's own held-out flights.

    python results/planner_gap.py CHECKPOINT [CHECKPOINT ...]   # prints one JSON line per checkpoint

Each agent flies the held-out cluttered episodes of ``mad eval`` (64, scene seed 12345, no side margin, walls off,
latent mode, mean actions); in every state it reaches, the privileged planner (``planner:privileged``, default
settings) is asked what it would do. The gap is the squared distance of the two actions in the agent's normalised
units ([-1, 1] per axis over the action box), summed over the axes and averaged over each episode's steps, then
over the episodes of each outcome (``y``: the lateral axis alone). What docs/agents.md "Imitation of the privileged
planner" quotes.
"""

from __future__ import annotations

import dataclasses
import json
import sys

import torch

from mad.algos.checkpoints import load_agent
from mad.algos.collect import normalise_action
from mad.envs.curriculum import CurriculumConfig
from mad.envs.navigation import NavigationEnv
from mad.planners.policies import PrivilegedPolicy
from mad.planners.primitives import PlannerConfig

EPISODES, SEED = 64, 12345


@torch.no_grad()
def planner_gap(checkpoint: str) -> dict:
    make_policy, cfg = load_agent(checkpoint)
    scene = dataclasses.replace(cfg.env.scene, kind="cluttered", side_margin=0.0, side_walls=False)
    env_cfg = dataclasses.replace(cfg.env, scene=scene, seed=SEED, n_envs=EPISODES, curriculum=CurriculumConfig())
    torch.manual_seed(SEED)
    env = NavigationEnv(env_cfg)
    agent, planner = make_policy(env), PrivilegedPolicy(env, PlannerConfig())
    obs, is_first = env.reset(), torch.ones(EPISODES, dtype=torch.bool)
    gap = torch.zeros(EPISODES, 3)  # summed over each episode's steps, per axis
    steps = torch.zeros(EPISODES)
    done = torch.zeros(EPISODES, dtype=torch.bool)
    outcome = ["other"] * EPISODES
    for _ in range(env.max_episode_steps + 1):
        seen = {**obs, "is_first": is_first}
        action, expert = agent(seen), planner(seen)
        squared = (normalise_action(env, action) - normalise_action(env, expert)).square()
        gap += torch.where(done[:, None], 0.0, squared)
        steps += (~done).float()
        obs, _, terminated, truncated, info = env.step(action)
        is_first = terminated | truncated
        if "episode" in info:
            episode = info["episode"]
            for i in (episode["done"] & ~done).nonzero()[:, 0].tolist():
                outcome[i] = "success" if episode["success"][i] else "collision" if episode["collision"][i] else "other"
            done |= episode["done"]
        if done.all():
            break
    per_episode = gap / steps.clamp_min(1)[:, None]  # [episodes, 3]
    out = {"checkpoint": checkpoint, "gap": round(float(per_episode.sum(-1).mean()), 4)}
    for kind in ("success", "collision", "other"):
        rows = [i for i, o in enumerate(outcome) if o == kind]
        if rows:
            chosen = per_episode[rows]
            out[kind] = {"episodes": len(rows), "gap": round(float(chosen.sum(-1).mean()), 4),
                         "gap_y": round(float(chosen[:, 1].mean()), 4)}  # fmt: skip
    return out


if __name__ == "__main__":
    torch.set_num_threads(1)
    for path in sys.argv[1:]:
        print(json.dumps(planner_gap(path)))
