"""Grid-map throughput: NavigationEnv with camera + occupancy (OGM) + visibility (VGM) maps.

    python bench/grid.py --scene cluttered forest --n-envs 64 256 1024 --steps 100 --repeats 5 [--compile]
        [--backend auto|torch|numba]

Prints one JSON line per (scene, n_envs): median env-steps/s with camera + OGM + VGM (``--history``, default
exact), the time per map (the grid phase of a step, and its OGM / VGM parts timed on their own, per batch and per
env), voxel evaluations per second as the paper counts them (n_envs x n_voxels x steps / s, each voxel getting an
occupancy and a visibility value), and as references measured in the same run: the VGM update under both history
rules (the exact history and the paper's anchor carry-over) on the same inputs, the same env with grids off and
(for the numba backend) the VGM updates of the torch reference kernels.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics

# isort: off
import mad  # noqa: F401  (before torch: sets the OpenMP spin count, see mad/__init__.py)
import torch

# isort: on
from sim import host_syncs_per_step, median_ms, run_cli, run_header, timed_run

from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.sim.frames import body_rotation, yaw_rotation
from mad.sim.gridmap import BACKENDS, HISTORIES, Grid, GridConfig, occupancy
from mad.sim.scene import SceneConfig
from mad.sim.visibility_history import make_history


def throughput(cfg: NavigationConfig, args: argparse.Namespace) -> tuple[NavigationEnv, float, dict[str, float]]:
    env = NavigationEnv(cfg)
    env.reset()
    timed_run(env, args.warmup)
    median = statistics.median(timed_run(env, args.steps) for _ in range(args.repeats))
    env.profile = {}
    timed_run(env, args.steps)
    phases = {f"{name}_ms": round(1e3 * value / args.steps, 3) for name, value in env.profile.items()}
    env.profile = None
    return env, cfg.n_envs * args.steps / median, phases


def map_parts(env: NavigationEnv, repeats: int) -> dict[str, float]:
    """ms per call of the OGM and of the VGM update under both history rules (``exact``: mark the frame's
    segments in the history window and view it; ``anchors``: the paper's current frame + carry-over) on the env's
    current batch, and of the torch reference kernels when the env runs another backend."""
    state, grid, camera = env.state, env.grid, env.camera
    frame = yaw_rotation(state.heading)
    origin, rotation = camera.pose(state.position, body_rotation(state.thrust, state.heading), env.mount)
    frames = (env.obs["depth"], camera, origin, rotation, state.position, frame)
    calls = {"ogm_ms": lambda: occupancy(grid, env.scene, state.position, frame)}
    backends = [grid.backend] + (["torch"] if grid.backend != "torch" else [])
    for backend in backends:
        for rule in HISTORIES:
            cfg = dataclasses.replace(grid.cfg, backend=backend, history=rule)
            history = make_history(Grid(cfg, env.device, compile=grid.compiled, sync_free=grid.sync_free), env.n_envs)
            history.reset(torch.arange(env.n_envs, device=env.device))
            history.update(*frames)  # a placed window / a previous map, as in a running episode
            suffix = "" if backend == grid.backend else "_torch_reference"
            calls[f"vgm_{rule}_ms{suffix}"] = lambda history=history: history.update(*frames)
    return {name: round(median_ms(call, env.device, repeats), 3) for name, call in calls.items()}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", default="auto", choices=BACKENDS, help="grid.backend of the visibility kernels")
    parser.add_argument("--history", default="exact", choices=HISTORIES, help="grid.history of the env run")
    parser.add_argument("--history-cells", type=int, default=GridConfig.history_cells, help="grid.history_cells")


def bench(scene: str, n_envs: int, args: argparse.Namespace) -> dict:
    base = NavigationConfig(
        n_envs=n_envs,
        device=args.device,
        seed=0,
        compile=args.compile,
        scene=SceneConfig(kind=scene, sparsity=args.sparsity),
        grid_maps=True,
        grid=GridConfig(backend=args.backend, history=args.history, history_cells=args.history_cells),
        sync_free=args.sync_free,
    )
    env, steps_per_s, phases = throughput(base, args)
    with torch.no_grad():
        parts = map_parts(env, args.repeats)
    n_voxels = env.grid.n_voxels
    _, reference, _ = throughput(dataclasses.replace(base, grid_maps=False), args)
    return {
        **run_header("grid", scene, n_envs, args),
        "backend": env.grid.backend,
        "grid_shape": list(env.grid.shape),
        "voxel_size": env.grid.voxel_size,
        "env_steps_per_s": round(steps_per_s, 1),
        "voxel_evaluations_per_s": float(f"{steps_per_s * n_voxels:.4g}"),
        **phases,
        **parts,
        "history": env.grid.cfg.history,
        "history_cells": env.grid.cfg.history_cells,
        "map_ms_per_env": round((parts["ogm_ms"] + parts[f"vgm_{env.grid.cfg.history}_ms"]) / n_envs, 5),
        "sync_free": env.sync_free,
        "host_syncs_per_step": host_syncs_per_step(env),
        "env_steps_per_s_without_grids": round(reference, 1),
        "slowdown_vs_without_grids": round(reference / steps_per_s, 2),
        "exact_history_cost_vs_anchors": round(parts["vgm_exact_ms"] / parts["vgm_anchors_ms"], 2),
        **(
            {
                f"vgm_{rule}_speedup_vs_torch": round(parts[f"vgm_{rule}_ms_torch_reference"] / parts[key], 2)
                for rule in HISTORIES
                for key in [f"vgm_{rule}_ms"]
            }
            if "vgm_exact_ms_torch_reference" in parts
            else {}
        ),
    }


if __name__ == "__main__":
    run_cli(__doc__, bench, add_arguments)
