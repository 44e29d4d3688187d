"""Grid-map throughput: NavigationEnv with camera + occupancy (OGM) + visibility (VGM) maps.

    python bench/grid.py --scene cluttered forest --n-envs 64 256 1024 --steps 100 --repeats 5 [--compile]
        [--backend auto|torch|numba]

Prints one JSON line per (scene, n_envs): median env-steps/s with camera + OGM + VGM, the time per map (the grid
phase of a step, and its OGM / VGM parts timed on their own, per batch and per env), voxel evaluations per second
as the paper counts them (n_envs x n_voxels x steps / s, each voxel getting an occupancy and a visibility value),
and as references measured in the same run, the same env with grids off and (for the numba backend) the VGM
update of the torch reference kernels on the same inputs.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics

import torch
from sim import median_ms, run_cli, run_header, timed_run

from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.sim.frames import body_rotation, yaw_rotation
from mad.sim.gridmap import BACKENDS, Grid, GridConfig, occupancy, update_visibility
from mad.sim.scene import SceneConfig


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
    """ms per call of the OGM and of the VGM update (current frame + carry-over) on the env's current batch, and
    of the torch reference VGM kernels when the env runs another backend."""
    state, grid, camera = env.state, env.grid, env.camera
    reference = Grid(dataclasses.replace(grid.cfg, backend="torch"), env.device, compile=grid.compiled)
    frame = yaw_rotation(state.heading)
    origin, rotation = camera.pose(state.position, body_rotation(state.thrust, state.heading), env.mount)
    depth, history = env.obs["depth"], env.obs["visibility"]
    calls = {
        "ogm_ms": lambda: occupancy(grid, env.scene, state.position, frame),
        "vgm_ms": lambda: update_visibility(
            grid, history, state.position, frame, depth, camera, origin, rotation, state.position, frame
        ),
    }
    if grid.backend != "torch":
        calls["vgm_ms_torch_reference"] = lambda: update_visibility(
            reference, history, state.position, frame, depth, camera, origin, rotation, state.position, frame
        )
    return {name: round(median_ms(call, env.device, repeats), 3) for name, call in calls.items()}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", default="auto", choices=BACKENDS, help="grid.backend of the visibility kernels")


def bench(scene: str, n_envs: int, args: argparse.Namespace) -> dict:
    base = NavigationConfig(
        n_envs=n_envs,
        device=args.device,
        seed=0,
        compile=args.compile,
        scene=SceneConfig(kind=scene, sparsity=args.sparsity),
        grid_maps=True,
        grid=GridConfig(backend=args.backend),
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
        "map_ms_per_env": round((parts["ogm_ms"] + parts["vgm_ms"]) / n_envs, 5),
        "env_steps_per_s_without_grids": round(reference, 1),
        "slowdown_vs_without_grids": round(reference / steps_per_s, 2),
        **(
            {"vgm_speedup_vs_torch": round(parts["vgm_ms_torch_reference"] / parts["vgm_ms"], 2)}
            if "vgm_ms_torch_reference" in parts
            else {}
        ),
    }


if __name__ == "__main__":
    run_cli(__doc__, bench, add_arguments)
