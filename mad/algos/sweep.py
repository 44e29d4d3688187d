"""Seed sweeps (``mad sweep``): one ``mad train`` process per seed, a few at a time, one thread each on CPU.

Seed ``N`` of a sweep named ``NAME`` trains in ``ROOT/NAME-seedN`` (the folder grouping :mod:`mad.eval.curves`
expects), its output in ``ROOT/NAME-seedN.log``. A seed whose folder already holds a checkpoint is resumed
(``--resume``: the run's saved config, the overrides extending it), so rerunning an interrupted sweep continues
its unfinished seeds and leaves the finished ones, which stop at once, as they are.

On a cluster, :func:`submit_sweep` hands the same commands to a scheduler through submitit (one Slurm job per
seed; ``pip install 'mad[slurm]'``) instead of running them here.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from mad.algos.run import CHECKPOINT
from mad.config import ConfigError

SEEDS = re.compile(r"^\d+(-\d+)?(,\d+(-\d+)?)*$")


def parse_seeds(text: str) -> list[int]:
    """``"0-3"`` -> [0, 1, 2, 3]; ``"0,2,5-6"`` -> [0, 2, 5, 6] (sorted, each once)."""
    if not SEEDS.match(text.replace(" ", "")):
        raise ValueError(f"--seeds {text!r}: give seeds as N, N-M or a comma list of them (e.g. 0-7 or 0,2,5)")
    seeds: set[int] = set()
    for part in text.replace(" ", "").split(","):
        first, _, last = part.partition("-")
        low, high = int(first), int(last or first)
        if high < low:
            raise ValueError(f"--seeds {text!r}: the range {part} is empty")
        seeds.update(range(low, high + 1))
    return sorted(seeds)


@dataclass
class SeedRun:
    """One seed's ``mad train`` command and where it trains and logs."""

    seed: int
    run_dir: Path
    argv: list[str]

    @property
    def log(self) -> Path:
        return self.run_dir.with_name(f"{self.run_dir.name}.log")


def seed_runs(algo: str, preset: str, seeds: list[int], root: Path, name: str, overrides: list[str]) -> list[SeedRun]:
    """The command of every seed: a fresh run, or ``--resume`` where the seed's folder holds a checkpoint."""
    runs = []
    for seed in seeds:
        run_dir = Path(root) / f"{name}-seed{seed}"
        base = [sys.executable, "-m", "mad.cli", "train", "--algo", algo, "--run-dir", str(run_dir)]
        if (run_dir / CHECKPOINT).is_file():
            argv = [*base, "--resume", *overrides]
        else:
            argv = [*base, "--preset", preset, "--seed", str(seed), *overrides]
        runs.append(SeedRun(seed, run_dir, argv))
    return runs


def thread_environment(threads: int) -> dict[str, str]:
    """The environment of a seed's process: this one's, with ``threads`` intra-op threads."""
    return {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}


def submit_sweep(
    runs: list[SeedRun], folder: Path, threads: int, parameters: dict, cluster: str | None = None
) -> list[str]:
    """Submit every seed's command as one job through submitit (``cluster``: None picks Slurm where it is
    installed; ``"local"`` runs the jobs as local processes, what the tests use) with the executor
    ``parameters`` (e.g. ``slurm_partition``, ``timeout_min``, ``gpus_per_node``, ``cpus_per_task``); returns the
    job ids. Each job's output goes to submitit's logs in ``folder``."""
    try:
        import submitit
    except ImportError as error:
        raise ConfigError("--launcher slurm needs submitit: pip install 'mad[slurm]'") from error
    executor = submitit.AutoExecutor(folder=folder, cluster=cluster)
    executor.update_parameters(**parameters)
    env = thread_environment(threads)
    jobs = [executor.submit(submitit.helpers.CommandFunction(run.argv, env=env)) for run in runs]
    return [job.job_id for job in jobs]


def run_sweep(runs: list[SeedRun], parallel: int, threads: int = 1, poll_seconds: float = 1.0) -> dict[int, int]:
    """Run the seeds' commands, at most ``parallel`` at once, each with ``threads`` intra-op threads; returns
    every seed's exit code (0: finished)."""
    if parallel < 1:
        raise ValueError(f"--parallel must be >= 1, got {parallel}")
    env = thread_environment(threads)
    pending, running, codes = list(runs), {}, {}
    while pending or running:
        while pending and len(running) < parallel:
            run = pending.pop(0)
            run.log.parent.mkdir(parents=True, exist_ok=True)
            with run.log.open("ab") as log:
                running[run.seed] = subprocess.Popen(run.argv, stdout=log, stderr=subprocess.STDOUT, env=env)
        for seed, process in list(running.items()):
            if process.poll() is not None:
                codes[seed] = process.returncode
                del running[seed]
        if running:
            time.sleep(poll_seconds)
    return codes
