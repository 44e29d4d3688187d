"""The planners' tuning sweep: mean success over four forest cells on tuning seeds (9000 + sparsity), never the
benchmark's (7000 + sparsity), for each configuration given as JSON overrides of ``PlannerConfig``.

    python bench/tune_planner.py depth '{"default": {}, "no-speed-limit": {"sensing_speed_limit": false}}'

Cells: (sparsity, desired speed) = (10, 5), (10, 10), (20, 7), (30, 10), 20 episodes each. Prints one JSON line per
configuration: the per-cell (success, collision, peak speed) and the mean success.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import torch

from mad.envs.evaluation import evaluate_policy
from mad.envs.navigation import NavigationConfig
from mad.eval.benchmarks import forest_cell_config
from mad.planners.policies import PLANNERS, make_planner
from mad.planners.primitives import PlannerConfig

CELLS = ((10.0, 5.0), (10.0, 10.0), (20.0, 7.0), (30.0, 10.0))
TUNING_SEED = 9000
EPISODES = 20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("planner", choices=PLANNERS)
    parser.add_argument("configs", help='JSON object {"tag": {PlannerConfig field: value, ...}, ...}')
    args = parser.parse_args()
    torch.set_num_threads(1)
    for tag, overrides in json.loads(args.configs).items():
        start, cells = time.time(), []
        for sparsity, speed in CELLS:
            cell = forest_cell_config(NavigationConfig(), sparsity, speed, EPISODES)
            cell = dataclasses.replace(cell, seed=TUNING_SEED + round(sparsity))
            scores = evaluate_policy(cell, make_planner(args.planner, PlannerConfig(**overrides)), EPISODES, False)
            cells.append({
                "sparsity": sparsity, "speed": speed, "success": scores["success_rate"],
                "collision": scores["collision_rate"], "peak_speed": round(scores["peak_speed"], 2),
            })  # fmt: skip
        mean = sum(c["success"] for c in cells) / len(cells)
        print(json.dumps({"planner": args.planner, "tag": tag, "overrides": overrides, "mean_success": mean,
                          "cells": cells, "seconds": round(time.time() - start)}), flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
