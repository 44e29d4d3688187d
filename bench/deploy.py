"""Latency of one deployed control step: ``DeployedPolicy.act`` (onnxruntime: observation, policy and setpoint
graphs, input checks included) beside the PyTorch eager step of the same policy, measured in the same run.

    python bench/deploy.py --preset cpu paper --threads 1 2 --calls 2000 --repeats 5

For each MAD-Dreamer model preset (untrained weights of that size: latency does not depend on training) the
policy is exported once, then each repeat times ``--calls`` calls at batch 1 after a warm-up, feeding the
recurrent state back as onboard code does: the whole ``act`` (input checks, observation function, policy graph,
attitude setpoint) and the policy graph's session run alone, for the float32 and the int8 graph, beside the
PyTorch eager step of the float graph. Prints one JSON line per (preset, precision, threads), ``{"bench":
"deploy", ...}``, with p50 / p99 in milliseconds (medians over repeats) and the eager / ``act`` ratio. The
paper's onboard figure is about 4 ms on an Intel i7-1260P.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from mad.algos.collect import hover_action
from mad.algos.dreamer import ActorCritic
from mad.algos.dreamer_trainer import DreamerTrainConfig
from mad.algos.latent_policy import LatentActor
from mad.algos.world_model_trainer import env_spaces
from mad.config import load_config
from mad.deploy.export import PolicyStep, export_agent
from mad.deploy.fly import odometry_of
from mad.deploy.runtime import DeployedPolicy
from mad.envs.navigation import NavigationEnv
from mad.models.world_model import WorldModel


def build(preset: str) -> tuple[WorldModel, LatentActor, DreamerTrainConfig]:
    cfg = load_config(DreamerTrainConfig, f"mad-dreamer/{preset}", ["env.device=cpu", "env.compile=false"])
    torch.manual_seed(0)
    model = WorldModel(cfg.model, env_spaces(cfg.env)).eval()
    env = NavigationEnv(dataclasses.replace(cfg.env, n_envs=1, grid_maps=False))  # for the hover action only
    agent = ActorCritic(cfg.agent, model.rssm.feature_size, 3, hover_action(env)).eval()
    return model, LatentActor(agent.actor, reads_proprioception=False), cfg


def percentiles(seconds: list[float]) -> tuple[float, float]:
    values = np.asarray(seconds) * 1e3
    return float(np.percentile(values, 50)), float(np.percentile(values, 99))


def time_onnx(
    directory: Path, env: NavigationEnv, threads: int, calls: int, precision: str
) -> tuple[float, float, float, float]:
    """(p50, p99) of a whole ``act`` call, then of the policy graph's session run alone, in ms."""
    runtime = DeployedPolicy(directory, threads=threads, precision=precision)
    obs = env.reset()
    depth, odometry = obs["depth"].numpy(), odometry_of(env)
    target, speed = env.scene.target.numpy(), 3.0
    for _ in range(50):
        runtime.act(depth, odometry, target, speed)
    act_times, graph_times = [], []
    session = runtime.session
    for _ in range(calls):
        start = time.perf_counter()
        runtime.act(depth, odometry, target, speed)
        act_times.append(time.perf_counter() - start)
    feed = {
        "depth": depth,
        "sensory": runtime.observe(odometry, target, speed),
        "deter": runtime.deter,
        "stoch": runtime.stoch,
        "previous_action": runtime.previous_action,
        "is_first": runtime.is_first,
        "latent_noise": runtime.latent_noise(),
    }
    for _ in range(calls):
        start = time.perf_counter()
        _, feed["previous_action"], feed["deter"], feed["stoch"] = session.run(None, feed)
        graph_times.append(time.perf_counter() - start)
    return (*percentiles(act_times), *percentiles(graph_times))


def time_eager(step: PolicyStep, env: NavigationEnv, threads: int, calls: int) -> tuple[float, float]:
    torch.set_num_threads(threads)
    rssm = step.model.rssm
    obs = env.reset()
    depth, sensory = obs["depth"], obs["proprioception"]
    deter, stoch = torch.zeros(1, rssm.deter), torch.zeros(1, rssm.groups * rssm.classes)
    action, is_first = torch.zeros(1, 3), torch.zeros(1, dtype=torch.bool)
    noise = torch.full((1, rssm.groups * rssm.classes), 0.5)  # the latent mode
    times = []
    with torch.inference_mode():
        for i in range(calls + 50):
            start = time.perf_counter()
            _, action, deter, stoch = step(depth, sensory, deter, stoch, action, is_first, noise)
            if i >= 50:
                times.append(time.perf_counter() - start)
    return percentiles(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", nargs="+", default=["cpu", "paper"], choices=["tiny", "cpu", "paper"])
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--calls", type=int, default=2000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    for preset in args.preset:
        model, actor, cfg = build(preset)
        used = [model.image_encoder, model.sensory_encoder, model.rssm, actor]  # what the policy graph runs
        parameters = sum(p.numel() for module in used if module is not None for p in module.parameters())
        with tempfile.TemporaryDirectory() as folder:
            directory = Path(folder)
            source = {"preset": f"mad-dreamer/{preset}", "weights": "untrained"}
            export_agent(model, actor, cfg.env, directory, source, int8=True)
            env = NavigationEnv(dataclasses.replace(cfg.env, n_envs=1, grid_maps=False, seed=1))
            step = PolicyStep(model, actor, env.action_low[0], env.action_high[0]).eval()
            for threads in args.threads:
                eager = [time_eager(step, env, threads, args.calls) for _ in range(args.repeats)]
                eager_p50, eager_p99 = (statistics.median(r[i] for r in eager) for i in (0, 1))
                for precision in ("float32", "int8"):
                    onnx = [time_onnx(directory, env, threads, args.calls, precision) for _ in range(args.repeats)]
                    act_p50, act_p99, graph_p50, graph_p99 = (statistics.median(r[i] for r in onnx) for i in range(4))
                    record = {
                        "bench": "deploy",
                        "preset": preset,
                        "precision": precision,
                        "threads": threads,
                        "batch": 1,
                        "policy_parameters": parameters,
                        "onnx_act_p50_ms": round(act_p50, 4),
                        "onnx_act_p99_ms": round(act_p99, 4),
                        "onnx_policy_graph_p50_ms": round(graph_p50, 4),
                        "onnx_policy_graph_p99_ms": round(graph_p99, 4),
                        "eager_step_p50_ms": round(eager_p50, 4),
                        "eager_step_p99_ms": round(eager_p99, 4),
                        "eager_over_onnx_act_p50": round(eager_p50 / act_p50, 2),
                        "calls": args.calls,
                        "repeats": args.repeats,
                    }
                    print(json.dumps(record), flush=True)


if __name__ == "__main__":
    main()
