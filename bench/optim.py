"""Adam's step on the learners' networks: PyTorch's default on CPU (a Python loop over the tensors, what the
learners use) against its ``foreach`` (multi-tensor) and ``fused`` (one kernel) implementations.

    python bench/optim.py --preset tiny cpu --repeats 5

Per preset, the MAD-Dreamer world model, actor and critic: milliseconds per ``step()`` (median of ``--repeats``
runs of 50 steps on random gradients, one thread) and the ratios default / foreach and default / fused, one JSON
line each. The learners keep the default: the fused step rounds differently in the last bits, which changes the
learning tests' trajectories, and under it MAD-SHAC's failed a seed of its sweep (docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time

# isort: off
import mad  # noqa: F401  (before torch: sets the OpenMP spin count, see mad/__init__.py)
import torch

# isort: on

from mad.algos.dreamer_trainer import DreamerTrainConfig, DreamerTrainer
from mad.config import load_config


def step_ms(optimizer: torch.optim.Optimizer, repeats: int, steps: int = 50) -> float:
    for _ in range(5):
        optimizer.step()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(steps):
            optimizer.step()
        times.append((time.perf_counter() - start) / steps * 1e3)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", nargs="+", default=["tiny", "cpu"])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    for preset in args.preset:
        cfg = load_config(DreamerTrainConfig, f"mad-dreamer/{preset}", ["tensorboard=false"])
        with tempfile.TemporaryDirectory() as run_dir:
            trainer = DreamerTrainer(cfg, run_dir)
        modules = {"world_model": trainer.model, "actor": trainer.agent.actor, "critic": trainer.agent.critic}
        for name, module in modules.items():
            parameters = list(module.parameters())
            for p in parameters:
                p.grad = torch.randn_like(p)
            default = step_ms(torch.optim.Adam(parameters, lr=1e-4, foreach=False), args.repeats)
            foreach = step_ms(torch.optim.Adam(parameters, lr=1e-4, foreach=True), args.repeats)
            fused = step_ms(torch.optim.Adam(parameters, lr=1e-4, fused=True), args.repeats)
            record = {"bench": "optim", "preset": preset, "module": name, "tensors": len(parameters)}
            record |= {"parameters": sum(p.numel() for p in parameters), "default_ms": round(default, 3)}
            record |= {"foreach_ms": round(foreach, 3), "fused_ms": round(fused, 3)}
            record |= {"foreach_speedup": round(default / foreach, 2), "fused_speedup": round(default / fused, 2)}
            print(json.dumps(record), flush=True)


if __name__ == "__main__":
    main()
