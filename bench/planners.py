"""Per-step cost of the planner baselines (one replan: sensing, map update, primitive prediction, cost, choice)
beside the deployed ONNX policy's control step, measured in the same run.

    python bench/planners.py --batch 1 20 256 --steps 150 --repeats 3 --threads 1

Each planner flies ``--batch`` envs of the densest benchmark forest (sparsity 10, 7 m/s desired) for ``--steps``
control steps (its maps fill as they would in a benchmark episode); the time of every policy call is kept and
the median over steps is reported, then the median over ``--repeats``, in ms per call and per env. The reference is
``DeployedPolicy.act`` of the ``cpu`` MAD-Dreamer preset's exported graph at batch 1 (untrained weights; latency
does not depend on training). Prints one JSON line per (method, batch), ``{"bench": "planners", ...}``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import tempfile
import time
from pathlib import Path

import torch
from deploy import build, time_onnx

from mad.deploy.export import export_agent
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.eval.benchmarks import forest_cell_config
from mad.planners.policies import PLANNERS, make_planner


def time_planner(name: str, batch: int, steps: int) -> float:
    """Median seconds of one planner call over ``steps`` steps of ``batch`` envs."""
    env = NavigationEnv(forest_cell_config(NavigationConfig(), 10.0, 7.0, batch))
    policy = make_planner(name)(env)
    obs = env.reset()
    is_first = torch.ones(batch, dtype=torch.bool)
    times = []
    with torch.no_grad():
        for _ in range(steps):
            start = time.perf_counter()
            action = policy({**obs, "is_first": is_first})
            times.append(time.perf_counter() - start)
            obs, _, terminated, truncated, _ = env.step(action)
            is_first = terminated | truncated
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", nargs="+", type=int, default=[1, 20, 256])
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model, actor, cfg = build("cpu")
    with tempfile.TemporaryDirectory() as folder:
        export_agent(model, actor, cfg.env, Path(folder), {"preset": "mad-dreamer/cpu", "weights": "untrained"})
        env = NavigationEnv(dataclasses.replace(cfg.env, n_envs=1, grid_maps=False, seed=1))
        onnx = statistics.median(time_onnx(Path(folder), env, args.threads, 500, "float32")[0] for _ in range(3))
    reference = {"bench": "planners", "method": "onnx-policy (mad-dreamer cpu)", "batch": 1}
    print(json.dumps({**reference, "ms_per_call": round(onnx, 3), "ms_per_env": round(onnx, 3),
                      "threads": args.threads}))  # fmt: skip
    for name in PLANNERS:
        for batch in args.batch:
            runs = [time_planner(name, batch, args.steps) for _ in range(args.repeats)]
            ms = 1e3 * statistics.median(runs)
            print(json.dumps({
                "bench": "planners", "method": f"{name}-planner", "batch": batch, "ms_per_call": round(ms, 3),
                "ms_per_env": round(ms / batch, 3), "vs_onnx_per_env": round(ms / batch / onnx, 2),
                "runs_ms": [round(1e3 * r, 2) for r in runs], "threads": args.threads,
            }), flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
