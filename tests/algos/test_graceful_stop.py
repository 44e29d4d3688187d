"""A stop request (SIGTERM, Ctrl-C) during ``mad train``: checkpoint, clean exit, resumable."""

import signal
import subprocess
import sys
import time

import pytest

from mad.algos.run import CHECKPOINT
from mad.utils.checkpoint import load_checkpoint
from mad.utils.metrics import read_metrics


@pytest.mark.parametrize("algo", ["ppo", "mad-dreamer"])
def test_sigterm_checkpoints_and_the_run_resumes(tmp_path, algo):
    """``kill`` (SIGTERM) of a ``mad train`` process mid-run: it finishes the step, checkpoints what it has done
    since the last checkpoint (none is due in this run) and exits cleanly; ``--resume`` goes on from there."""
    run = tmp_path / "run"
    command = [sys.executable, "-m", "mad.cli", "train", "--algo", algo, "--preset", "tiny", "--run-dir", str(run)]
    settings = ["env_steps=100000000", "log_every=1", "checkpoint_minutes=1000", "tensorboard=false"]
    if algo == "mad-dreamer":
        settings.append("eval_every=100000000")
    process = subprocess.Popen([*command, *settings], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        records = []
        while len(records) < 2 and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.5)
            metrics = run / "metrics.jsonl"
            records = [r for r in read_metrics(metrics) if "updates" in r] if metrics.is_file() else []
        assert len(records) >= 2, "the run logged no updates in time"
        process.send_signal(signal.SIGTERM)
        _, errors = process.communicate(timeout=120)
    finally:
        process.kill()
    assert process.returncode == 0, errors[-2000:]
    assert "stopped on request" in errors
    saved = load_checkpoint(run / CHECKPOINT)
    assert saved["env_steps"] >= records[-1]["step"] and saved["updates"] >= records[-1]["updates"]
    resumed = subprocess.run(
        [*command, "--resume", f"env_steps={saved['env_steps'] + 1}", *settings[1:]],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert load_checkpoint(run / CHECKPOINT)["env_steps"] > saved["env_steps"]
