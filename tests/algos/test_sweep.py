"""Seed sweeps: seed parsing, one folder per seed named for mad plot, resumed where a checkpoint exists, at most
--parallel processes at once, exit codes reported; and a real two-seed tiny PPO sweep through the CLI."""

from __future__ import annotations

import json
import sys
import time

import pytest

from mad.algos.run import CHECKPOINT
from mad.algos.sweep import SeedRun, parse_seeds, run_sweep, seed_runs, submit_sweep
from mad.cli import main


def test_parse_seeds():
    assert parse_seeds("0-3") == [0, 1, 2, 3]
    assert parse_seeds("5,0,2-3,2") == [0, 2, 3, 5]
    for bad in ("", "a", "3-1", "1-", "-2"):
        with pytest.raises(ValueError, match="--seeds"):
            parse_seeds(bad)


def test_seed_runs_name_the_folders_and_resume_where_a_checkpoint_is(tmp_path):
    (tmp_path / "ppo-cpu-seed1").mkdir()
    (tmp_path / "ppo-cpu-seed1" / CHECKPOINT).write_bytes(b"")
    runs = seed_runs("ppo", "cpu", [0, 1], tmp_path, "ppo-cpu", ["env_steps=100"])
    assert [run.run_dir.name for run in runs] == ["ppo-cpu-seed0", "ppo-cpu-seed1"]
    fresh, resumed = (run.argv for run in runs)
    assert fresh[fresh.index("--seed") + 1] == "0" and "--resume" not in fresh and fresh[-1] == "env_steps=100"
    assert "--resume" in resumed and "--seed" not in resumed and resumed[-1] == "env_steps=100"
    assert fresh[fresh.index("--algo") + 1] == resumed[resumed.index("--algo") + 1] == "ppo"
    assert runs[0].log == tmp_path / "ppo-cpu-seed0.log"


def test_run_sweep_keeps_at_most_parallel_processes_and_reports_exit_codes(tmp_path):
    """Four jobs that each record their start and end times, two at a time: never more than two overlap; a failing
    job's exit code comes back."""
    script = "import sys, time, pathlib; p = pathlib.Path(sys.argv[1]); t = time.time(); time.sleep(0.4); " \
             "p.write_text(f'{t} {time.time()}'); sys.exit(int(sys.argv[2]))"  # fmt: skip
    runs = [SeedRun(seed, tmp_path / f"job-seed{seed}", [sys.executable, "-c", script,
                                                          str(tmp_path / f"t{seed}"), str(int(seed == 2))])
            for seed in range(4)]  # fmt: skip
    start = time.time()
    codes = run_sweep(runs, parallel=2, poll_seconds=0.05)
    assert codes == {0: 0, 1: 0, 2: 1, 3: 0}
    spans = [tuple(map(float, (tmp_path / f"t{seed}").read_text().split())) for seed in range(4)]
    for t in [s for s, _ in spans]:
        assert sum(1 for s, e in spans if s <= t < e) <= 2
    assert time.time() - start >= 0.8  # two rounds of 0.4 s
    with pytest.raises(ValueError, match="--parallel"):
        run_sweep(runs, parallel=0)


def test_cli_sweep_trains_two_seeds_and_resumes(tmp_path, capsys):
    args = ["sweep", "--algo", "ppo", "--preset", "tiny", "--seeds", "0-1", "--parallel", "2", "--root",
            str(tmp_path), "env_steps=256"]  # fmt: skip
    assert main(args) == 0
    first = json.loads(capsys.readouterr().out)["sweep"]
    assert [r["resumed"] for r in first] == [False, False] and all(r["exit_code"] == 0 for r in first)
    for seed in (0, 1):
        assert (tmp_path / f"ppo-tiny-seed{seed}" / CHECKPOINT).is_file()
    assert main(args) == 0  # both finished: resumed, and they stop at once
    assert [r["resumed"] for r in json.loads(capsys.readouterr().out)["sweep"]] == [True, True]
    run = str(tmp_path / "ppo-tiny-seed0")
    assert main(["train", "--run-dir", run, "--resume"]) == 0  # resumes as PPO (the run's algorithm.txt)
    capsys.readouterr()
    assert main(["train", "--algo", "shac", "--run-dir", run, "--resume"]) == 2
    assert "trains ppo" in capsys.readouterr().err


def test_submitit_launcher_runs_each_seed_as_a_job(tmp_path):
    """The Slurm path through submitit's local executor (the same submission, jobs as local processes)."""
    pytest.importorskip("submitit")
    runs = seed_runs("ppo", "tiny", [0, 1], tmp_path, "ppo-tiny", ["env_steps=128"])
    jobs = submit_sweep(runs, tmp_path / "slurm", threads=1, parameters={"timeout_min": 5}, cluster="local")
    assert len(jobs) == 2 and len(set(jobs)) == 2
    deadline = time.time() + 300
    while not all((run.run_dir / CHECKPOINT).is_file() for run in runs) and time.time() < deadline:
        time.sleep(1.0)
    for run in runs:
        assert (run.run_dir / CHECKPOINT).is_file(), list((tmp_path / "slurm").glob("*"))
