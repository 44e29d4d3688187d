"""The ``mad`` command line.

    mad rollout --scene forest --sparsity 20 --n-envs 4 --steps 300 --policy straight --out run.npz [key=value ...]
    mad viz rollout run.npz --out run.png
    mad rollout --grids --n-envs 2 --steps 100 --out grids.npz
    mad viz grid grids.npz --env 0 --step 40 --out grid.png --gif grid.gif

Each subcommand is a pair of small functions: ``_add_<name>(subparsers)`` declares its arguments and sets
``func`` to ``_cmd_<name>(args) -> int``; register new ones (train, sweep, eval, bench, report, viz, export, fly) in
:func:`build_parser`. Heavy imports (torch, matplotlib) happen inside the command functions so that ``mad --help``
stays fast. Expected failures (:class:`~mad.config.ConfigError`, ``ValueError``, ``FileNotFoundError``) print
``error: <message>`` to stderr and exit with code 2, like argparse's own usage errors.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from mad.config import ConfigError
from mad.utils.io import strict_json as _json  # a command's result: NaN becomes null

EXIT_USAGE = 2
SCENES = ("cluttered", "forest", "corridor")
POLICIES = (
    "random",
    "hover",
    "straight",
    "wander",
    "explore",
)  # mirrors mad.envs.policies.POLICIES (kept here for a torch-free --help)
SUCCESS_RULES = ("arrival", "hold")  # mirrors mad.envs.navigation.SUCCESS_RULES


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mad", description="MAD quadrotor simulator tools.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_rollout(commands)
    _add_train_wm(commands)
    _add_eval_wm(commands)
    _add_train(commands)
    _add_sweep(commands)
    _add_eval(commands)
    _add_plot(commands)
    _add_slim(commands)
    _add_export(commands)
    _add_fly(commands)
    bench = commands.add_parser(
        "bench", help="the paper's navigation benchmarks", description="The paper's navigation benchmarks."
    )
    bench_commands = bench.add_subparsers(dest="bench_command", required=True, metavar="BENCHMARK")
    for benchmark in BENCH:
        _add_bench(bench_commands, benchmark)
    _add_report(commands)
    viz = commands.add_parser("viz", help="figures of saved results", description="Figures of saved results.")
    viz_commands = viz.add_subparsers(dest="viz_command", required=True, metavar="WHAT")
    _add_viz_rollout(viz_commands)
    _add_viz_grid(viz_commands)
    _add_viz_wm(viz_commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mad`` console script; returns the exit code (0 ok, 2 usage / config / input error)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exit_:  # argparse already printed its message
        return exit_.code if isinstance(exit_.code, int) else EXIT_USAGE
    try:
        return args.func(args)
    except (ConfigError, ValueError, FileNotFoundError) as error:
        print(f"error: {error}", file=sys.stderr)
        return EXIT_USAGE


# --------------------------------------------------------------------------------------------------- rollout
def _add_rollout(commands) -> None:
    p = commands.add_parser(
        "rollout",
        help="run a scripted policy and save every step to .npz",
        description="Run a scripted policy in the navigation env and save the rollout (docs/rollout_format.md). "
        "Trailing key=value pairs override NavigationConfig fields (values parsed as YAML), e.g. "
        "scene.n_obstacles=20 camera.width=64; they apply after the flags. An 'env.' prefix is accepted.",
    )
    p.add_argument("--scene", metavar="{" + ",".join(SCENES) + "}", help="scene kind (default: cluttered)")
    p.add_argument("--sparsity", type=float, help="forest: area per tree in m^2 (default: 20)")
    p.add_argument("--n-envs", type=int, default=16, help="parallel envs (default: %(default)s)")
    p.add_argument("--steps", type=int, default=300, help="control steps (default: %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="env seed; the random policy uses seed + 1 (default: 0)")
    p.add_argument("--policy", choices=POLICIES, default="straight", help="scripted policy (default: %(default)s)")
    p.add_argument("--out", required=True, metavar="FILE.npz", help="output file (written atomically)")
    p.add_argument("--no-depth", action="store_true", help="turn the depth camera off")
    p.add_argument(
        "--grids",
        action="store_true",
        help="also record the robocentric occupancy and visibility grid maps (needs the depth camera)",
    )
    p.add_argument("overrides", nargs="*", metavar="key=value", help="NavigationConfig overrides")
    p.set_defaults(func=_cmd_rollout)


def rollout_config(args: argparse.Namespace):
    """The resolved :class:`NavigationConfig` of a ``mad rollout`` call: defaults, then flags, then overrides."""
    from mad.config import apply_overrides, from_dict, to_dict
    from mad.envs.navigation import NavigationConfig

    data = to_dict(NavigationConfig())
    data["n_envs"], data["seed"] = args.n_envs, args.seed
    if args.scene is not None:
        data["scene"]["kind"] = args.scene
    if args.sparsity is not None:
        data["scene"]["sparsity"] = args.sparsity
    if args.no_depth:
        data["render_depth"] = False
    if args.grids:
        if args.no_depth:
            raise ConfigError("--grids needs the depth camera (the visibility map is built from it); drop --no-depth")
        data["grid_maps"] = True
    cfg = from_dict(NavigationConfig, data)
    overrides = [item.removeprefix("env.") for item in args.overrides]
    return apply_overrides(cfg, overrides)


def _cmd_rollout(args: argparse.Namespace) -> int:
    from mad.eval.rollout import collect_rollout, save_rollout

    cfg = rollout_config(args)
    data = collect_rollout(cfg, args.steps, args.policy)
    path = save_rollout(args.out, data)
    done = data["terminated"] | data["truncated"]
    summary = {
        "file": str(path),
        "steps": args.steps,
        "envs": cfg.n_envs,
        "episodes_finished": int(done.sum()),
        "successes": int(data["success"].sum()),
        "collisions": int(data["collision"].sum()),
    }
    print(_json(summary))
    return 0


# ------------------------------------------------------------------------------------------- world model
WM_PRESETS = ("tiny", "cpu", "paper")


def _add_train_wm(commands) -> None:
    p = commands.add_parser(
        "train-wm",
        help="train the MAD world model alone from a behaviour policy's data",
        description="Collect data with a scripted behaviour policy and train the world model from replay "
        "(mad/algos/world_model_trainer.py). Writes config.yaml, metrics.jsonl, tensorboard/, checkpoint.pt and "
        "replay.pt to --run-dir. Trailing key=value pairs override WorldModelTrainConfig fields, e.g. "
        "model.target=depth env.scene.kind=forest time_limit_minutes=60.",
    )
    _add_run_arguments(p)
    p.set_defaults(func=_cmd_train_wm)


def _add_run_arguments(p) -> None:
    """The arguments every training command takes."""
    p.add_argument("--preset", choices=WM_PRESETS, default="cpu", help="size preset (default: %(default)s)")
    p.add_argument("--run-dir", required=True, metavar="DIR", help="output folder")
    p.add_argument("--seed", type=int, help="seed (default: the preset's)")
    p.add_argument("--resume", action="store_true", help="continue the run in --run-dir from its checkpoint")
    p.add_argument("--device", help="where the envs and networks run: cpu or cuda[:N] (sets env.device)")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")


def _cmd_train_wm(args: argparse.Namespace) -> int:
    from mad.algos.world_model_trainer import WorldModelTrainConfig, WorldModelTrainer

    return _run_trainer(WorldModelTrainConfig, WorldModelTrainer, "wm", args)


def _run_trainer(
    config_class, trainer_class, presets: str, args: argparse.Namespace, algorithm: str | None = None
) -> int:
    """Build the run config (preset + overrides, or the saved config on --resume), train, print JSON lines; a
    named ``algorithm`` is recorded in the run folder (``algorithm.txt``) for later resumes. Under ``torchrun``
    every rank trains its share and rank 0 prints and writes (:mod:`mad.utils.distributed`)."""
    from pathlib import Path

    from mad.algos.run import CONFIG
    from mad.config import load_config
    from mad.utils.distributed import shutdown

    overrides = list(args.overrides) + ([f"seed={args.seed}"] if args.seed is not None else [])
    overrides += [f"env.device={args.device}"] if args.device else []
    if args.resume:  # the saved config is the run's; overrides may only extend it (e.g. env_steps)
        cfg = load_config(config_class, Path(args.run_dir) / CONFIG, overrides)
    else:
        cfg = load_config(config_class, f"{presets}/{args.preset}", overrides)
    try:
        trainer = trainer_class(cfg, args.run_dir, resume=args.resume)
        main = trainer.world.main
        if algorithm is not None and main:
            (Path(args.run_dir) / ALGORITHM_FILE).write_text(algorithm + "\n")
        if main:
            print(_json({"run_dir": args.run_dir, "world_size": trainer.world.size,
                         "parameters": trainer.parameter_counts()}))  # fmt: skip
        evaluation = trainer.train()
        if main:
            print(_json({"env_steps": trainer.env_steps, "updates": trainer.updates, **evaluation}))
    finally:
        shutdown()
    return 0


# ---------------------------------------------------------------------------------------------- agents
ALGORITHMS = (
    "mad-dreamer",
    "dreamer",
    "ppo",
    "shac",
    "mad-ppo",
    "mad-shac",
)  # mirrors mad.algos.registry.ALGORITHMS (torch-free --help)


def _add_train(commands) -> None:
    p = commands.add_parser(
        "train",
        help="train an agent (the main job)",
        description="Train a navigation agent online in the simulator: mad-dreamer (imagination actor-critic on "
        "the MAD world model), dreamer (the same agent reconstructing depth, the DreamerV3 baseline), ppo (depth "
        "CNN actor, privileged critic), shac (the same actor trained through the differentiable simulator), or "
        "mad-ppo / mad-shac (their actor reads MAD's features, MAD trained alongside or loaded with "
        "mad.checkpoint=PATH). "
        "Writes config.yaml, metrics.jsonl, tensorboard/, checkpoint.pt (and replay.pt for the world-model agents) "
        "to --run-dir. Trailing key=value pairs override the config, e.g. env.scene.kind=forest "
        "time_limit_minutes=30 agent.actor_lr=1e-4.",
    )
    p.add_argument("--algo", choices=ALGORITHMS, help="learner (default: mad-dreamer; on --resume: the run's own)")
    _add_run_arguments(p)
    p.set_defaults(func=_cmd_train)


def _add_sweep(commands) -> None:
    p = commands.add_parser(
        "sweep",
        help="train several seeds as separate processes",
        description="Train one run per seed, --parallel at a time, each a 'mad train' process with --threads intra-op "
        "threads, in ROOT/NAME-seedN (logs in ROOT/NAME-seedN.log), the folders 'mad plot' groups. A seed whose "
        "folder holds a checkpoint is resumed, so rerunning a sweep finishes its unfinished seeds. Trailing "
        "key=value pairs override every seed's config.",
    )
    p.add_argument("--algo", choices=ALGORITHMS, default="mad-dreamer", help="learner (default: %(default)s)")
    p.add_argument("--preset", choices=WM_PRESETS, default="cpu", help="size preset (default: %(default)s)")
    p.add_argument("--seeds", required=True, help="seeds: N, N-M or a comma list (e.g. 0-7)")
    p.add_argument("--parallel", type=int, default=2, help="seeds trained at once (default: %(default)s)")
    p.add_argument("--threads", type=int, default=1, help="intra-op threads per seed (default: %(default)s)")
    p.add_argument("--root", default="runs", metavar="DIR", help="where the seed folders go (default: %(default)s)")
    p.add_argument("--name", help="sweep name (default: ALGO-PRESET)")
    p.add_argument(
        "--launcher",
        choices=("processes", "slurm"),
        default="processes",
        help="processes: run the seeds here, --parallel at a time; slurm: submit one job per seed with submitit "
        "(pip install 'mad[slurm]'; job logs in ROOT/slurm) and return (default: %(default)s)",
    )
    p.add_argument("--partition", help="slurm: partition")
    p.add_argument("--time-minutes", type=int, default=240, help="slurm: job time limit (default: %(default)s)")
    p.add_argument("--gpus", type=int, default=0, help="slurm: GPUs per job (default: %(default)s)")
    p.add_argument("--cpus", type=int, default=4, help="slurm: CPU cores per job (default: %(default)s)")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides")
    p.set_defaults(func=_cmd_sweep)


def _cmd_sweep(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mad.algos.sweep import parse_seeds, run_sweep, seed_runs, submit_sweep

    if args.threads < 1:
        raise ValueError(f"--threads must be >= 1, got {args.threads}")
    runs = seed_runs(args.algo, args.preset, parse_seeds(args.seeds), args.root, args.name or f"{args.algo}-"
                     f"{args.preset}", list(args.overrides))  # fmt: skip
    if args.launcher == "slurm":
        if args.time_minutes < 1 or args.cpus < 1 or args.gpus < 0:
            raise ValueError("--time-minutes and --cpus must be >= 1, --gpus >= 0")
        parameters = {"timeout_min": args.time_minutes, "gpus_per_node": args.gpus, "cpus_per_task": args.cpus}
        if args.partition:
            parameters["slurm_partition"] = args.partition
        jobs = submit_sweep(runs, Path(args.root) / "slurm", args.threads, parameters)
        submitted = [
            {"seed": run.seed, "run_dir": str(run.run_dir), "job": job} for run, job in zip(runs, jobs, strict=True)
        ]
        print(_json({"sweep": submitted}))
        return 0
    codes = run_sweep(runs, args.parallel, args.threads)
    summary = [{"seed": run.seed, "run_dir": str(run.run_dir), "resumed": "--resume" in run.argv,
                "exit_code": codes[run.seed], "log": str(run.log)} for run in runs]  # fmt: skip
    print(_json({"sweep": summary}))
    return 0 if all(code == 0 for code in codes.values()) else 1


ALGORITHM_FILE = "algorithm.txt"  # beside a run's config: the learner that trains it, for --resume


def _cmd_train(args: argparse.Namespace) -> int:
    """Train ``--algo`` (on --resume: the run's own learner, from its ``algorithm.txt``; an --algo that names
    another is an error)."""
    from pathlib import Path

    from mad.algos.registry import ALGORITHMS as REGISTRY

    recorded = Path(args.run_dir) / ALGORITHM_FILE
    name = args.algo or "mad-dreamer"
    if args.resume and recorded.is_file():
        saved = recorded.read_text().strip()
        if args.algo is not None and args.algo != saved:
            raise ValueError(f"--algo {args.algo}: the run in {args.run_dir} trains {saved}; drop --algo to resume it")
        name = saved
    algorithm = REGISTRY[name]
    return _run_trainer(algorithm.config, algorithm.trainer, algorithm.presets, args, name)


def _add_eval(commands) -> None:
    p = commands.add_parser(
        "eval",
        help="score an agent checkpoint (or a planner baseline) on navigation episodes",
        description="Fly --episodes episodes (one per env, mean actions) with the agent of CHECKPOINT and print "
        "JSON: success / collision / time-out / out-of-arena rates, mean and peak speed, path length, completion "
        "time. With --plot, also fly 4 episodes and draw their trajectories. CHECKPOINT planner:privileged or "
        "planner:depth flies a planner baseline (docs/planners.md) on the default env with the scene arguments.",
    )
    p.add_argument("checkpoint", metavar="CHECKPOINT", help="a checkpoint, or planner:privileged / planner:depth")
    _add_latent_argument(p)
    _add_scene_arguments(p)
    p.set_defaults(func=_cmd_eval)


def _add_latent_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--latent",
        choices=("mode", "sample"),
        help="agents on a world model: act on the posterior's latent mode (default; deterministic) or on a sample "
        "of it (what the actor was trained on; seeded by --seed)",
    )


def _add_scene_arguments(p: argparse.ArgumentParser) -> None:
    """The evaluation arguments ``mad eval`` and ``mad fly`` share."""
    p.add_argument("--scene", choices=SCENES, help="scene kind (default: the run's)")
    p.add_argument("--sparsity", type=float, help="forest: area per tree in m^2 (default: the run's)")
    p.add_argument(
        "--obstacles", type=int, help="cluttered: obstacle count before clearance removal (default: the run's)"
    )
    p.add_argument("--max-speed", type=float, help="desired max speed in m/s for every episode (default: the run's)")
    p.add_argument(
        "--side-margin",
        type=float,
        help="cluttered / forest: free arena beside the obstacle area in m, each side (0: the way to the target "
        "leads through the obstacles; default: the run's)",
    )
    p.add_argument(
        "--side-walls",
        choices=("on", "off"),
        help="cluttered / forest: visible walls at the arena's lateral limits (default: the run's)",
    )
    p.add_argument(
        "--success-rule",
        choices=SUCCESS_RULES,
        help="arrival: reaching the target ends the episode as a success; hold: a success is being at the target "
        "when the time limit ends the flight (DiffAero's rule; default: the run's)",
    )
    p.add_argument("--episodes", type=int, default=64, help="episodes (default: %(default)s)")
    p.add_argument("--seed", type=int, default=12345, help="scene seed (default: %(default)s, unseen in training)")
    p.add_argument("--out", metavar="FILE.json", help="also write the JSON here")
    p.add_argument("--plot", metavar="FILE.png", help="trajectory figure of 4 episodes")
    p.add_argument("--device", default="cpu", help="where the episodes fly: cpu or cuda[:N] (default: %(default)s)")


def eval_env_config(env, args: argparse.Namespace):
    """The run's env config ``env`` with the scene, sparsity, obstacle count, side margin and walls, speed, success
    rule, seed and device asked for (no grid maps: agents act on depth and proprioception; no simulator
    gradients; no curriculum). A run trained on a GPU evaluates on the CPU by default."""
    import dataclasses

    scene = env.scene
    if args.scene is not None:
        scene = dataclasses.replace(scene, kind=args.scene)
    if args.sparsity is not None:
        scene = dataclasses.replace(scene, sparsity=args.sparsity)
    if args.obstacles is not None:
        scene = dataclasses.replace(scene, n_obstacles=args.obstacles)
    if args.side_margin is not None:
        scene = dataclasses.replace(scene, side_margin=args.side_margin)
    if args.side_walls is not None:
        scene = scene.with_side_walls(args.side_walls == "on")
    max_speed = env.max_speed if args.max_speed is None else (args.max_speed, args.max_speed)
    rule = env.success_rule if args.success_rule is None else args.success_rule
    from mad.envs.curriculum import CurriculumConfig

    return dataclasses.replace(
        env, scene=scene, max_speed=max_speed, success_rule=rule, seed=args.seed, grid_maps=False, differentiable=False,
        curriculum=CurriculumConfig(), device=args.device,
    )  # fmt: skip


def _cmd_eval(args: argparse.Namespace) -> int:
    from mad.algos.checkpoints import load_agent

    if args.checkpoint.startswith("planner:"):
        from mad.envs.navigation import NavigationConfig

        if args.latent:
            raise ValueError(f"--latent applies to agents on a world model, not to {args.checkpoint}")
        policy, source = _planner(args.checkpoint)
        return _score(policy, eval_env_config(NavigationConfig(), args), args, source)
    policy, cfg = load_agent(args.checkpoint, args.device, latent=args.latent)
    source = {"checkpoint": args.checkpoint, **({"latent": args.latent} if args.latent else {})}
    return _score(policy, eval_env_config(cfg.env, args), args, source)


def _planner(method: str):
    """The ``env -> policy`` factory of ``planner:NAME`` and the source fields its JSON records."""
    from mad.config import to_dict
    from mad.planners.policies import PLANNERS, make_planner
    from mad.planners.primitives import PlannerConfig

    name = method.removeprefix("planner:")
    if name not in PLANNERS:
        raise ValueError(f"{method}: no such planner; choose planner:{' or planner:'.join(PLANNERS)}")
    return make_planner(name), {"planner": name, "planner_config": to_dict(PlannerConfig())}


def _score(policy, env_cfg, args: argparse.Namespace, source: dict) -> int:
    """Fly ``args.episodes`` episodes with ``policy`` (an ``env -> policy`` factory), print the JSON of ``mad eval``
    (``source`` first), write it to ``args.out`` and the trajectories of 4 episodes to ``args.plot`` if asked."""
    import dataclasses
    from pathlib import Path

    from mad.envs.evaluation import evaluate_policy

    scores = evaluate_policy(env_cfg, policy, args.episodes)
    summary = {**source, "scene": env_cfg.scene.kind, "seed": args.seed, **scores}
    if env_cfg.scene.kind == "forest":
        summary["sparsity"] = env_cfg.scene.sparsity
    if env_cfg.scene.kind == "cluttered":
        summary["obstacles"] = env_cfg.scene.n_obstacles
    if env_cfg.scene.kind in ("cluttered", "forest"):
        summary["side_margin"] = env_cfg.scene.side_margin
        summary["side_walls"] = env_cfg.scene.side_walls
    summary["max_speed"] = list(env_cfg.max_speed)
    summary["success_rule"] = env_cfg.success_rule
    text = _json(summary)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    if args.plot:
        from mad.eval.plots import plot_rollout
        from mad.eval.rollout import collect_rollout

        steps = max(1, round(env_cfg.episode_time / env_cfg.dynamics.dt))
        data = collect_rollout(dataclasses.replace(env_cfg, n_envs=4), steps, policy, label="agent")
        plot_rollout(data, args.plot)
    return 0


def _add_export(commands) -> None:
    p = commands.add_parser(
        "export",
        help="export an agent as an ONNX policy",
        description="Write DIR/policy.onnx (encoders, RSSM posterior step, actor mean; recurrent state and previous "
        "action as inputs and outputs; dynamic batch) and policy.json (shapes, units, frames, camera, grid, the "
        "observation and setpoint conventions) for the MAD-Dreamer / DreamerV3 / MAD-PPO / MAD-SHAC agent of "
        "CHECKPOINT.",
    )
    p.add_argument("checkpoint", metavar="CHECKPOINT")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--int8", action="store_true", help="also write policy_int8.onnx (int8 weights)")
    p.set_defaults(func=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    from mad.deploy.export import export_policy

    manifest = export_policy(args.checkpoint, args.out, int8=args.int8)
    print(_json({"checkpoint": args.checkpoint, "manifest": str(manifest)}))
    return 0


def _add_fly(commands) -> None:
    p = commands.add_parser(
        "fly",
        help="fly an exported ONNX policy in the simulator",
        description="Fly --episodes episodes with the policy exported to DIR through the onnxruntime runtime "
        "(mad.deploy.runtime: odometry and depth in, command out; no PyTorch model in the loop) and print the JSON "
        "of mad eval.",
    )
    p.add_argument("directory", metavar="DIR", help="a folder written by mad export")
    _add_latent_argument(p)
    _add_scene_arguments(p)
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads (default: %(default)s)")
    p.add_argument("--precision", choices=["float32", "int8"], default="float32", help="graph (default: %(default)s)")
    p.set_defaults(func=_cmd_fly)


def _cmd_fly(args: argparse.Namespace) -> int:
    from mad.deploy.fly import deployed_policy, exported_env_config

    env_cfg = eval_env_config(exported_env_config(args.directory), args)
    latent = args.latent or "mode"
    policy = deployed_policy(args.directory, args.threads, args.precision, latent, args.seed)
    return _score(policy, env_cfg, args, {"policy": args.directory, "precision": args.precision, "latent": latent})


def _add_eval_wm(commands) -> None:
    p = commands.add_parser(
        "eval-wm",
        help="reconstruction and open-loop prediction scores of a world-model checkpoint",
        description="Collect held-out episodes (seed + 2000) with the run's behaviour policy and print JSON: "
        "posterior reconstruction scores and open-loop prior rollouts k = 1..horizon after a context, with "
        "trivial baselines, and the predicted termination probability and reward at each termination from k steps "
        "before it (mad/models/reconstruction.py).",
    )
    p.add_argument("checkpoint", metavar="CHECKPOINT", help="checkpoint.pt of a 'mad train-wm' run")
    p.add_argument("--scene", metavar="{" + ",".join(SCENES) + "}", help="scene kind (default: the run's)")
    p.add_argument("--envs", type=int, default=16, help="held-out envs (default: %(default)s)")
    p.add_argument("--steps", type=int, default=200, help="steps per held-out env (default: %(default)s)")
    p.add_argument("--out", metavar="FILE.json", help="also write the JSON here")
    p.set_defaults(func=_cmd_eval_wm)


def _cmd_eval_wm(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mad.algos.checkpoints import load_world_model
    from mad.algos.world_model_trainer import held_out_set
    from mad.models.reconstruction import score_world_model
    from mad.utils.checkpoint import load_checkpoint

    model, cfg = load_world_model(args.checkpoint)
    payload = load_checkpoint(args.checkpoint)
    progress = {key: payload[key] for key in ("env_steps", "updates", "train_seconds") if key in payload}
    sequences = held_out_set(cfg, args.envs, args.steps, args.scene)
    scores = score_world_model(model, sequences, cfg.context, cfg.horizon)
    text = _json({"checkpoint": args.checkpoint, "scene": args.scene or cfg.env.scene.kind, **progress, **scores})
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")
    return 0


def _add_slim(commands) -> None:
    p = commands.add_parser(
        "slim",
        help="weights-only copy of a checkpoint, for shipping",
        description="Write a weights-only copy of CHECKPOINT (no optimiser, RNG or generator state; with --half "
        "float16 weights): it loads in mad eval, mad viz wm and mad export like the original, but cannot resume.",
    )
    p.add_argument("checkpoint", metavar="CHECKPOINT")
    p.add_argument("--out", required=True, metavar="FILE.pt")
    p.add_argument("--half", action="store_true", help="store floating-point tensors as float16")
    p.set_defaults(func=_cmd_slim)


def _cmd_slim(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mad.utils.checkpoint import load_checkpoint, save_checkpoint, slim_checkpoint

    path = save_checkpoint(args.out, slim_checkpoint(load_checkpoint(args.checkpoint), args.half))
    sizes = {"bytes_in": Path(args.checkpoint).stat().st_size, "bytes_out": path.stat().st_size}
    print(_json({"checkpoint": args.checkpoint, "out": str(path), "half": args.half, **sizes}))
    return 0


def _add_plot(commands) -> None:
    p = commands.add_parser(
        "plot",
        help="learning curves of training runs (mean and std over seeds)",
        description="Draw learning curves from the metrics.jsonl of each RUN_DIR (paper Fig. 8 style). Runs named "
        "NAME-seedN / NAME-sN / NAME_N are seeds of group NAME: one line (mean) and band (std) per group.",
    )
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    p.add_argument("--out", required=True, metavar="FILE.png")
    p.add_argument(
        "--metric",
        action="append",
        help="metric to draw, repeatable (default: episode/success and episode/return)",
    )
    p.add_argument("--x", choices=("steps", "minutes"), default="steps", help="x axis (default: %(default)s)")
    p.add_argument("--smooth", type=int, default=5, help="moving-mean window in records (default: %(default)s)")
    p.set_defaults(func=_cmd_plot)


def _cmd_plot(args: argparse.Namespace) -> int:
    from mad.eval.curves import learning_curves_figure

    metrics = args.metric or ["episode/success", "episode/return"]
    path = learning_curves_figure(args.run_dirs, args.out, metrics, args.x, args.smooth)
    print(_json({"figure": str(path), "runs": args.run_dirs, "metrics": metrics}))
    return 0


# ----------------------------------------------------------------------------------------------------- bench
BENCH = {  # help and grid axes of each benchmark (mad.eval.benchmarks.BENCHMARKS; kept here so --help stays light)
    "forest": ("forest sparsity x desired speed grid (paper Fig. 11)", ("sparsity", "speed")),
    "corridor": ("5 m x 40 m corridor at several desired speeds (paper Fig. 12)", ("speed",)),
    "dynamic": ("open arena crossed by walking obstacles (paper Fig. 13)", ("walkers",)),
}
BENCH_AXES = {  # the help of each axis flag
    "sparsity": "m^2 per tree (default: 10 15 20 25 30)",
    "speed": "desired max speeds in m/s (forest default: 5 6 7 8 9 10; corridor: 5 7 10)",
    "walkers": "numbers of walking obstacles (default: 4 8 16)",
}


def _add_bench(commands, benchmark: str) -> None:
    summary, axes = BENCH[benchmark]
    p = commands.add_parser(
        benchmark,
        help=summary,
        description=f"Fly every method over the {benchmark} grid ({summary}; 20 seeded scenes per cell, "
        "the same for every method; arrival rule), one JSON per cell under OUT/<benchmark>/<method>/ (cells already "
        "there are skipped), then print the tables and draw the figures from all the cells under OUT. A METHOD is "
        "a checkpoint (trainer or slim) or planner:privileged / planner:depth. With no METHOD only the tables and "
        "figures are redone.",
    )
    p.add_argument("methods", nargs="*", metavar="METHOD", help="checkpoints or planner:NAME to fly")
    p.add_argument("--out", required=True, metavar="DIR", help="benchmark folder (cells, figures)")
    p.add_argument("--name", nargs="+", help="one name per METHOD (default: the file's stem, NAME-planner)")
    for axis in axes:
        p.add_argument(f"--{axis}", type=float, nargs="+", help=BENCH_AXES[axis])
    p.add_argument("--scenes", type=int, default=20, help="episodes per cell (default: %(default)s)")
    p.add_argument(
        "--latent", choices=("mode", "sample"), help="agents on a world model act on the latent mode or a sample"
    )
    p.add_argument("--force", action="store_true", help="fly cells again even if their JSON exists")
    p.set_defaults(func=_cmd_bench, benchmark=benchmark)


def _bench_methods(args: argparse.Namespace) -> list:
    """The :class:`~mad.eval.benchmarks.Method` of each METHOD argument."""
    from pathlib import Path

    from mad.algos.checkpoints import DEPTH_AGENTS, load_agent, load_run
    from mad.envs.navigation import NavigationConfig
    from mad.eval.benchmarks import Method

    planners = [m.removeprefix("planner:") if m.startswith("planner:") else None for m in args.methods]
    names = args.name or [
        f"{planner}-planner" if planner else Path(path).stem
        for planner, path in zip(planners, args.methods, strict=True)
    ]
    if len(names) != len(args.methods):
        raise ValueError(f"--name: {len(names)} names for {len(args.methods)} methods; give one per method")
    methods = []
    for name, planner, path in zip(names, planners, args.methods, strict=True):
        if planner is not None:
            policy, source = _planner(path)
            methods.append(Method(name, policy, NavigationConfig(), source))
            continue
        latent = args.latent if load_run(path)[0]["kind"] not in DEPTH_AGENTS else None
        policy, cfg = load_agent(path, latent=latent)
        source = {"checkpoint": str(path), **({"latent": latent} if latent else {})}
        methods.append(Method(name, policy, cfg.env, source))
    return methods


def _cmd_bench(args: argparse.Namespace) -> int:
    from pathlib import Path

    from mad.eval.benchmark_report import benchmark_figures
    from mad.eval.benchmarks import BENCHMARKS, load_cells, run_benchmark, table

    spec, out = BENCHMARKS[args.benchmark], Path(args.out)
    if args.methods:
        cells = spec.cells([getattr(args, axis) for axis in spec.axes])
        run_benchmark(args.benchmark, _bench_methods(args), out, cells, args.scenes, force=args.force)
    records = load_cells(out, args.benchmark)
    if not records:
        raise FileNotFoundError(f"{out}: no {args.benchmark} cells (give methods to fly)")
    print(table(records))
    figures = benchmark_figures(args.benchmark, records, out)
    print(_json({"cells": len(records), "figures": [str(path) for path in figures]}))
    return 0


def _add_report(commands) -> None:
    p = commands.add_parser(
        "report",
        help="one Markdown page of every benchmark under a folder",
        description="Gather every benchmark's cell JSON under DIR (mad bench ... --out DIR) into DIR/REPORT.md: "
        "setups, tables, figures (redrawn) and the commands that reproduce them.",
    )
    p.add_argument("out", metavar="DIR", help="benchmark folder")
    p.set_defaults(func=_cmd_report)


def _cmd_report(args: argparse.Namespace) -> int:
    from mad.eval.benchmark_report import write_report

    print(_json({"report": str(write_report(args.out))}))
    return 0


# ----------------------------------------------------------------------------------------------- viz rollout
def _add_viz_rollout(commands) -> None:
    p = commands.add_parser(
        "rollout",
        help="top-down trajectories and depth frames of a rollout file",
        description="Top-down scene and trajectories per env plus a strip of depth frames (PNG).",
    )
    p.add_argument("file", metavar="FILE.npz", help="file written by 'mad rollout'")
    p.add_argument("--out", required=True, metavar="FILE.png", help="output image")
    p.add_argument("--envs", type=int, nargs="+", metavar="ID", help="envs to draw (default: the first 4)")
    p.add_argument("--frames", type=int, default=8, help="depth frames in the strip (default: %(default)s)")
    p.set_defaults(func=_cmd_viz_rollout)


def _cmd_viz_rollout(args: argparse.Namespace) -> int:
    from mad.eval.plots import plot_rollout
    from mad.eval.rollout import load_rollout

    path = plot_rollout(load_rollout(args.file), args.out, env_ids=args.envs, n_frames=args.frames)
    print(_json({"file": str(path)}))
    return 0


# -------------------------------------------------------------------------------------------------- viz grid
def _add_viz_grid(commands) -> None:
    p = commands.add_parser(
        "grid",
        help="occupancy / visibility grid maps of one step of a 'mad rollout --grids' file",
        description="3-D voxel view, depth frame and top-down / side projections of the robocentric occupancy and "
        "visibility maps of one env at one step (PNG); --gif also animates the episode containing that step.",
    )
    p.add_argument("file", metavar="FILE.npz", help="file written by 'mad rollout --grids'")
    p.add_argument("--env", type=int, default=0, help="env id (default: %(default)s)")
    p.add_argument("--step", type=int, help="step index (default: the last recorded step of the env's first episode)")
    p.add_argument("--out", required=True, metavar="FILE.png", help="output image")
    p.add_argument("--gif", metavar="OUT.gif", help="also write an animation of the episode containing --step")
    p.add_argument("--frames", type=int, default=60, help="at most this many GIF frames (default: %(default)s)")
    p.set_defaults(func=_cmd_viz_grid)


def _cmd_viz_grid(args: argparse.Namespace) -> int:
    from mad.eval.plots import animate_grid, plot_grid
    from mad.eval.rollout import load_rollout

    data = load_rollout(args.file)
    path = plot_grid(data, args.out, env=args.env, step=args.step)
    summary = {"file": str(path)}
    if args.gif is not None:
        summary["gif"] = str(animate_grid(data, args.gif, env=args.env, step=args.step, max_frames=args.frames))
    print(_json(summary))
    return 0


# --------------------------------------------------------------------------------------------------- viz wm
def _add_viz_wm(commands) -> None:
    p = commands.add_parser(
        "wm",
        help="imagined rollout of a world model: prior vs posterior vs truth",
        description="Fly one held-out sequence (the run's behaviour policy, seed + 2000) and draw depth and "
        "maps of the open-loop prior prediction, the posterior reconstruction and the ground truth (PNG).",
    )
    p.add_argument("checkpoint", metavar="CHECKPOINT", help="checkpoint.pt of a 'mad train-wm' run")
    p.add_argument("--out", required=True, metavar="FILE.png", help="output image")
    p.add_argument("--window", type=int, default=0, help="which held-out sequence (default: %(default)s)")
    p.add_argument("--columns", type=int, default=8, help="time steps drawn (default: %(default)s)")
    p.add_argument("--curves", metavar="FILE.png", help="also draw the run's learning curves (metrics.jsonl beside it)")
    p.set_defaults(func=_cmd_viz_wm)


def _cmd_viz_wm(args: argparse.Namespace) -> int:
    from mad.algos.checkpoints import load_world_model
    from mad.algos.world_model_trainer import held_out_set
    from mad.eval.world_model_viz import imagination_figure
    from mad.models.reconstruction import episode_windows
    from mad.sim.gridmap import Grid

    model, cfg = load_world_model(args.checkpoint)
    windows = episode_windows(held_out_set(cfg, envs=4, steps=150), cfg.context + args.columns)
    count = windows["depth"].shape[0]
    if not 0 <= args.window < count:
        raise ValueError(f"--window={args.window} is out of range; allowed [0, {count - 1}]")
    window = {key: value[args.window : args.window + 1] for key, value in windows.items()}
    grid = Grid(cfg.env.grid)
    z_centres = grid.axis_centers[2].numpy()
    path = imagination_figure(model, window, grid.shape, z_centres, args.out, cfg.context, args.columns)
    result = {"file": str(path), "window": args.window, "windows": count}
    if args.curves:
        from pathlib import Path

        from mad.eval.world_model_viz import training_curves_figure
        from mad.utils.metrics import read_metrics

        metrics = Path(args.checkpoint).parent / "metrics.jsonl"
        if not metrics.is_file():
            raise FileNotFoundError(f"--curves: no metrics.jsonl beside {args.checkpoint!r}")
        result["curves"] = str(training_curves_figure(read_metrics(metrics), args.curves))
    print(_json(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
