"""Simulator throughput: env-steps/s of NavigationEnv with the depth camera on, split into phases.

    python bench/sim.py --scene cluttered forest --n-envs 64 256 1024 --steps 100 --repeats 5 [--compile]

Prints one JSON line per (scene, n_envs): the median env-steps/s over ``--repeats`` timed runs, the per-step time
of the env's phases (physics = dynamics + reward fused, observation, camera; from a separate profiled run), the
dynamics and the reward timed on their own, and, as a reference measured in the same run, a brute-force render
(every pixel against every obstacle, no culling) of the same frames; and the host reads of device values per step
(``host_syncs_per_step``, :class:`mad.utils.host_sync.HostSyncCounter`: 0 for ``--sync-free true``, the default
on CUDA).
The policy flies toward the target (thrust = g e_z + 2 (v_tar - v)), so episodes collide, succeed and reset.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

# isort: off
import mad  # noqa: F401  (before torch: sets the OpenMP spin count, see mad/__init__.py)
import torch

# isort: on

from mad.envs.navigation import NavigationConfig, NavigationEnv, score
from mad.sim import dynamics
from mad.sim.frames import body_rotation, local_to_world, yaw_rotation
from mad.sim.geometry import ground_ray_hit
from mad.sim.scene import SceneConfig
from mad.utils.host_sync import HostSyncCounter


def steer(env: NavigationEnv, obs: dict[str, torch.Tensor]) -> torch.Tensor:
    proprio = obs["proprioception"]
    action = 2.0 * (proprio[:, 0:3] - proprio[:, 3:6])
    action[:, 2] += env.cfg.dynamics.gravity
    return action


def brute_force_render(env: NavigationEnv) -> torch.Tensor:
    camera, scene, state = env.camera, env.scene, env.state
    origin, rotation = camera.pose(state.position, body_rotation(state.thrust, state.heading), env.mount)
    directions = torch.einsum("ij,nkj->nik", camera.pixel_directions, rotation)
    t = ground_ray_hit(origin, directions, scene.ground_height)
    for family in scene.families:
        if family.count:
            t = torch.minimum(t, family.ray_hit(origin, directions).amin(-1))
    return t


def split_physics(env: NavigationEnv, steps: int) -> dict[str, float]:
    """Per-step ms of the dynamics (clip, rotate, RK4) and of the reward (collision + eq. 3-6) on their own, on
    the env's current batch, with the env's compile setting (the env fuses both into one "physics" phase)."""
    cfg = env.cfg
    compiled = torch.compile if cfg.compile else (lambda fn: fn)

    def dynamics_only(state, action):
        command = local_to_world(dynamics.clip_command(action, env.params), yaw_rotation(state.heading))
        return dynamics.step(state, command, env.params, cfg.dynamics), command

    def reward_only(state, previous_thrust, command):
        return score(
            state, previous_thrust, command, env.scene, env.max_speed, cfg.reward, cfg.drone_radius, cfg.success_radius
        )

    run_dynamics, run_reward = compiled(dynamics_only), compiled(reward_only)
    action = steer(env, env.obs)
    out = {}
    with torch.no_grad():
        for name, call in (
            ("dynamics_ms", lambda: run_dynamics(env.state, action)),
            ("reward_ms", lambda: run_reward(env.state, env.state.thrust, action)),
        ):
            call()
            sync(env.device)
            start = time.perf_counter()
            for _ in range(steps):
                call()
            sync(env.device)
            out[name] = 1e3 * (time.perf_counter() - start) / steps
    return out


def run_header(name: str, scene: str, n_envs: int, args: argparse.Namespace) -> dict:
    """The fields that identify a benchmark line."""
    return {
        "bench": name,
        "scene": scene,
        "sparsity": args.sparsity if scene == "forest" else None,
        "n_envs": n_envs,
        "device": args.device,
        "compile": args.compile,
        "threads": torch.get_num_threads(),
    }


def median_ms(call, device: torch.device, repeats: int) -> float:
    """Median wall time of ``call()`` in ms over ``repeats`` runs, after one untimed call."""
    call()
    times = []
    for _ in range(repeats):
        sync(device)
        start = time.perf_counter()
        call()
        sync(device)
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed_run(env: NavigationEnv, steps: int) -> float:
    obs = env.obs
    sync(env.device)
    start = time.perf_counter()
    for _ in range(steps):
        obs, *_ = env.step(steer(env, obs))
    sync(env.device)
    return time.perf_counter() - start


def host_syncs_per_step(env: NavigationEnv, steps: int = 20) -> float:
    """Mean count of the operations per env step that read device values on the host (untimed)."""
    obs = env.obs
    with HostSyncCounter() as syncs:
        for _ in range(steps):
            obs, *_ = env.step(steer(env, obs))
    return syncs.total / steps


def bench(scene: str, n_envs: int, args: argparse.Namespace) -> dict:
    cfg = NavigationConfig(
        n_envs=n_envs,
        device=args.device,
        seed=0,
        compile=args.compile,
        scene=SceneConfig(kind=scene, sparsity=args.sparsity),
        sync_free=args.sync_free,
    )
    env = NavigationEnv(cfg)
    env.reset()
    timed_run(env, args.warmup)  # compile, allocator and cache warm-up
    seconds = [timed_run(env, args.steps) for _ in range(args.repeats)]
    median = statistics.median(seconds)
    env.profile = {}
    timed_run(env, args.steps)
    phases = {f"{name}_ms": 1e3 * value / args.steps for name, value in env.profile.items()}
    env.profile = None
    phases.update(split_physics(env, args.steps))
    with torch.no_grad():
        brute_ms = median_ms(lambda: brute_force_render(env), env.device, 3)
    return {
        **run_header("sim", scene, n_envs, args),
        "steps": args.steps,
        "repeats": args.repeats,
        "env_steps_per_s": round(n_envs * args.steps / median, 1),
        "env_steps_per_s_runs": [round(n_envs * args.steps / s, 1) for s in seconds],
        "step_ms": round(1e3 * median / args.steps, 3),
        **{key: round(value, 3) for key, value in phases.items()},
        "bruteforce_camera_ms": round(brute_ms, 3),
        "camera_speedup_vs_bruteforce": round(brute_ms / phases["camera_ms"], 2),
        "sync_free": env.sync_free,
        "host_syncs_per_step": host_syncs_per_step(env),
    }


def run_cli(doc: str, bench_one, add_arguments=None) -> None:
    """The command line shared by the benchmark scripts: one JSON line per (scene, n_envs); ``add_arguments``
    (a function of the parser) adds a script's own options."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--scene", nargs="+", default=["cluttered", "forest"], choices=["cluttered", "forest", "corridor"]
    )
    parser.add_argument("--sparsity", type=float, default=10.0, help="forest sparsity (m^2 per tree)")
    parser.add_argument("--n-envs", nargs="+", type=int, default=[64, 256, 1024])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--warmup", type=int, default=50, help="untimed steps first (compile, recompiles)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--compile", action="store_true", help="torch.compile the simulator (and grid) kernels")
    parser.add_argument(
        "--sync-free",
        default="auto",
        choices=["auto", "true", "false"],
        help="env.sync_free: fixed-shape kernels with no host reads (auto: on for CUDA)",
    )
    if add_arguments is not None:
        add_arguments(parser)
    args = parser.parse_args()
    args.sync_free = {"auto": None, "true": True, "false": False}[args.sync_free]
    for scene in args.scene:
        for n_envs in args.n_envs:
            print(json.dumps(bench_one(scene, n_envs, args)), flush=True)


if __name__ == "__main__":
    run_cli(__doc__, bench)
