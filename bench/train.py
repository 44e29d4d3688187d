"""Training throughput of each learner's preset: env steps and updates per second, updates included.

    python bench/train.py --algo mad-dreamer dreamer ppo shac --preset cpu --seconds 60 --repeats 3
    python bench/train.py --algo mad-dreamer --seconds 60 --repeats 3 --baseline 05fca5f [key=value ...]
    python bench/train.py --algo ppo mad-dreamer --seconds 60 --repeats 3 --nproc 1 2

Each repeat trains a fresh run (in a temporary folder, TensorBoard off) for ``--seconds`` of wall time after its
first update (the world-model agents first collect their prefill without updating; that phase is not timed, and
the Dreamer presets' one-off ``pretrain_updates`` burst after it is skipped), and reads the rates off its
``metrics.jsonl`` between the first and the last record. Prints one JSON line per algorithm
(``{"bench": "train", ...}``) with the medians over repeats. For scale, on this machine kind: DiffAero's PPO trains
at about 3,900 env-steps/s (n_envs 256, 18x32 camera) and its DreamerV3 at about 6.6 env-steps/s.

``--baseline REF`` also measures the same preset at git revision ``REF`` (checked out into a temporary worktree
and run from there, one repeat at a time, alternating with this code's repeats so that both see the same machine
load) and prints the ratios. Trailing ``key=value`` overrides apply to this code's runs only.

``--nproc N [N ...]`` measures data-parallel training instead: each repeat launches ``torchrun --standalone
--nproc_per_node=N -m mad.cli train`` (gloo on CPU; the preset's ``env.n_envs`` and batch split over the ranks,
``cores / N`` threads each), repeats of the world sizes alternating, and prints each world size's medians with its
speed-up over the first one (``{"bench": "train-ranks", ...}``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

# isort: off
import mad  # noqa: F401  (before torch: sets the OpenMP spin count, see mad/__init__.py)
import torch

# isort: on

from mad.algos.registry import ALGORITHMS
from mad.config import load_config
from mad.utils.metrics import read_metrics

PREFILL_STEPS_PER_S = 400.0  # a conservative collection rate, to size the untimed prefill phase


def rates(run_dir: Path) -> dict[str, float]:
    """(env steps, updates) per second between the first and the last metric record of a run."""
    records = [r for r in read_metrics(run_dir / "metrics.jsonl") if "train_minutes" in r and "updates" in r]
    if len(records) < 2:
        raise RuntimeError(f"{run_dir}: fewer than two metric records; raise --seconds")
    first, last = records[0], records[-1]
    seconds = 60.0 * (last["train_minutes"] - first["train_minutes"])
    return {
        "env_steps_per_s": (last["step"] - first["step"]) / seconds,
        "updates_per_s": (last["updates"] - first["updates"]) / seconds,
        "timed_seconds": seconds,
        "timed_env_steps": last["step"] - first["step"],
    }


def timed_overrides(base, seconds: float, extra: list[str]) -> list[str]:
    """The overrides of a timed run of the preset ``base`` (its config): ``seconds`` after the untimed prefill."""
    untimed = getattr(base, "prefill", 0) / PREFILL_STEPS_PER_S  # collection before the first update
    overrides = ["tensorboard=false", f"time_limit_minutes={(seconds + untimed) / 60.0}", *extra]
    if hasattr(base, "save_replay"):  # world-model agents: no replay files, no held-out scoring in the window
        overrides += ["save_replay=false", f"eval_every={10**12}", "log_every=5"]
    if getattr(base, "pretrain_updates", 0):  # a one-off world-model burst after the prefill, not the steady state
        overrides.append("pretrain_updates=0")
    return overrides


def bench(algo: str, preset: str, seconds: float, repeats: int, extra: list[str] = (), first_seed: int = 0) -> dict:
    algorithm = ALGORITHMS[algo]
    name = f"{algorithm.presets}/{preset}"
    overrides = timed_overrides(load_config(algorithm.config, name), seconds, list(extra))
    runs = []
    for repeat in range(repeats):
        cfg = load_config(algorithm.config, name, [*overrides, f"seed={first_seed + repeat}"])
        with tempfile.TemporaryDirectory() as folder:
            trainer = algorithm.trainer(cfg, Path(folder) / "run")
            trainer.train(progress=False)
            runs.append(rates(Path(folder) / "run"))
    return {
        "bench": "train",
        "algo": algo,
        "preset": preset,
        "n_envs": cfg.env.n_envs,
        "threads": torch.get_num_threads(),
        "repeats": repeats,
        **{key: statistics.median(r[key] for r in runs) for key in runs[0]},
    }


def launch_ranks(algo: str, preset: str, seconds: float, nproc: int, seed: int, extra: list[str]) -> dict:
    """One timed repeat of ``mad train`` on ``nproc`` ranks (rates from rank 0's metrics)."""
    algorithm = ALGORITHMS[algo]
    base = load_config(algorithm.config, f"{algorithm.presets}/{preset}")
    overrides = timed_overrides(base, seconds, [f"seed={seed}", *extra])
    threads = max(1, (os.cpu_count() or 1) // nproc)
    environment = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    with tempfile.TemporaryDirectory() as folder:
        run = Path(folder) / "run"
        command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}"]
        command += ["-m", "mad.cli", "train", "--algo", algo, "--preset", preset, "--run-dir", str(run), *overrides]
        done = subprocess.run(command, env=environment, capture_output=True, text=True, check=False)
        if done.returncode:
            raise RuntimeError(f"the {nproc}-rank run failed:\n{done.stderr[-3000:]}")
        return {**rates(run), "threads_per_rank": threads, "n_envs": base.env.n_envs}


def scale(args: argparse.Namespace, algo: str) -> list[dict]:
    """Alternating repeats of every world size in ``--nproc``; medians and the speed-up over the first size."""
    runs: dict[int, list[dict]] = {n: [] for n in args.nproc}
    for repeat in range(args.repeats):
        for nproc in args.nproc:
            runs[nproc].append(launch_ranks(algo, args.preset, args.seconds, nproc, repeat, args.overrides))
    keys = ("env_steps_per_s", "updates_per_s")
    medians = {n: {k: statistics.median(r[k] for r in rows) for k in keys} for n, rows in runs.items()}
    first = args.nproc[0]
    return [
        {
            "bench": "train-ranks",
            "algo": algo,
            "preset": args.preset,
            "nproc": nproc,
            "n_envs": rows[0]["n_envs"],
            "threads_per_rank": rows[0]["threads_per_rank"],
            "repeats": args.repeats,
            **medians[nproc],
            "updates_per_s_each": [r["updates_per_s"] for r in rows],
            **{f"speedup_{k}": medians[nproc][k] / medians[first][k] for k in keys},
        }
        for nproc, rows in runs.items()
    ]


def baseline_repeat(worktree: Path, algo: str, preset: str, seconds: float, seed: int) -> dict:
    """One repeat of this script's bench run on the package checked out in ``worktree`` (found first on the path)."""
    command = [sys.executable, __file__, "--algo", algo, "--preset", preset, "--seconds", str(seconds)]
    command += ["--repeats", "1", "--first-seed", str(seed)]
    environment = {**os.environ, "PYTHONPATH": str(worktree)}
    done = subprocess.run(command, cwd=worktree, env=environment, capture_output=True, text=True, check=False)
    if done.returncode:
        raise RuntimeError(f"the baseline's run failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def compare(args: argparse.Namespace, algo: str) -> dict:
    """Alternating repeats of this code and of ``--baseline``; medians of each and their ratios."""
    root = Path(__file__).resolve().parent.parent
    with tempfile.TemporaryDirectory() as folder:
        worktree = Path(folder) / "baseline"
        subprocess.run(
            ["git", "worktree", "add", "--detach", str(worktree), args.baseline],
            cwd=root,
            check=True,
            capture_output=True,
        )
        try:
            current, baseline = [], []
            for repeat in range(args.repeats):
                current.append(bench(algo, args.preset, args.seconds, 1, args.overrides, repeat))
                baseline.append(baseline_repeat(worktree, algo, args.preset, args.seconds, repeat))
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(worktree)], cwd=root, check=False)
    keys = ("env_steps_per_s", "updates_per_s")
    medians = {
        name: {k: statistics.median(r[k] for r in runs) for k in keys}
        for name, runs in (("current", current), ("baseline", baseline))
    }
    return {
        "bench": "train-compare",
        "algo": algo,
        "preset": args.preset,
        "baseline": args.baseline,
        "overrides": args.overrides,
        "repeats": args.repeats,
        "threads": torch.get_num_threads(),
        **{f"{name}_{k}": v for name, row in medians.items() for k, v in row.items()},
        "updates_per_s_each": {
            "current": [r["updates_per_s"] for r in current],
            "baseline": [r["updates_per_s"] for r in baseline],
        },
        **{f"ratio_{k}": medians["current"][k] / medians["baseline"][k] for k in keys},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--algo", nargs="+", choices=list(ALGORITHMS), default=list(ALGORITHMS))
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--seconds", type=float, default=60.0, help="timed wall time per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--first-seed", type=int, default=0, help="seed of the first repeat (one per repeat)")
    parser.add_argument("--baseline", default="", help="git revision to measure against in the same run")
    parser.add_argument("--nproc", type=int, nargs="+", help="world sizes to launch with torchrun and compare")
    parser.add_argument("overrides", nargs="*", help="key=value config overrides for this code's runs")
    args = parser.parse_args()
    if args.seconds <= 0 or args.repeats < 1:
        parser.error(f"--seconds must be > 0 and --repeats >= 1, got {args.seconds} and {args.repeats}")
    if args.nproc and (min(args.nproc) < 1 or args.baseline):
        parser.error(f"--nproc takes world sizes >= 1 (got {args.nproc}) and no --baseline")
    for algo in args.algo:
        if args.nproc:
            for row in scale(args, algo):
                print(json.dumps(row), flush=True)
        elif args.baseline:
            print(json.dumps(compare(args, algo)), flush=True)
        else:
            print(
                json.dumps(bench(algo, args.preset, args.seconds, args.repeats, args.overrides, args.first_seed)),
                flush=True,
            )


if __name__ == "__main__":
    main()
