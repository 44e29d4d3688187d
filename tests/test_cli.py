"""The ``mad`` command line: rollout, viz rollout and viz grid end to end, planner evaluation, and clean
exit-code-2 errors."""

from __future__ import annotations

import json
import subprocess
import sys

import matplotlib.image
import numpy as np
import pytest
from PIL import Image

from mad.cli import main
from mad.eval.rollout import load_rollout

SMALL = ["--n-envs", "2", "--steps", "5", "camera.height=6", "camera.width=8"]


def test_rollout_and_viz(tmp_path, capsys):
    out = tmp_path / "run.npz"
    code = main(
        [
            "rollout",
            "--scene",
            "forest",
            "--sparsity",
            "16",
            "--seed",
            "4",
            "--policy",
            "straight",
            "--out",
            str(out),
            *SMALL,
            "scene.width=8",
        ]
    )
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["file"] == str(out) and summary["steps"] == 5 and summary["envs"] == 2
    assert {"episodes_finished", "successes", "collisions"} <= summary.keys()
    data = load_rollout(out)
    assert data["position"].shape == (5, 2, 3) and data["depth"].shape == (5, 2, 6, 8)
    cfg = json.loads(str(data["config"]))
    assert cfg["scene"]["kind"] == "forest" and cfg["scene"]["sparsity"] == 16 and cfg["scene"]["width"] == 8
    assert cfg["seed"] == 4 and str(data["policy"]) == "straight"

    png = tmp_path / "figs" / "run.png"
    assert main(["viz", "rollout", str(out), "--out", str(png)]) == 0
    assert png.stat().st_size > 20_000
    image = matplotlib.image.imread(png)
    assert image.shape[0] > 300 and image.shape[1] > 300
    assert image[..., :3].std() > 0.05  # not blank
    assert len(np.unique(image[..., :3].reshape(-1, 3), axis=0)) > 50


def test_no_depth_and_overrides(tmp_path, capsys):
    out = tmp_path / "nodepth.npz"
    assert (
        main(
            [
                "rollout",
                "--scene",
                "corridor",
                "--policy",
                "hover",
                "--no-depth",
                "--out",
                str(out),
                *SMALL,
                "env.seed=9",
            ]
        )
        == 0
    )
    data = load_rollout(out)
    assert "depth" not in data and int(data["seed"]) == 9
    png = tmp_path / "nodepth.png"
    assert main(["viz", "rollout", str(out), "--out", str(png), "--envs", "1"]) == 0
    assert png.stat().st_size > 5_000


def test_grids_rollout_and_viz_grid(tmp_path, capsys):
    out = tmp_path / "grids.npz"
    argv = ["rollout", "--grids", "--policy", "straight", "--out", str(out), "--n-envs", "2", "--steps", "8"]
    assert main([*argv, "camera.height=6", "camera.width=8", "grid.voxel_size=0.5"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["file"] == str(out) and summary["steps"] == 8
    data = load_rollout(out)
    assert data["occupancy"].shape == data["visibility"].shape == (8, 2, 16, 16, 8)
    assert data["occupancy"].dtype == bool and data["initial_visibility"].shape[1:] == (16, 16, 8)
    assert float(data["grid_voxel_size"]) == 0.5 and json.loads(str(data["config"]))["grid_maps"] is True

    png, gif = tmp_path / "g" / "grid.png", tmp_path / "g" / "grid.gif"
    argv = ["viz", "grid", str(out), "--env", "1", "--step", "3", "--out", str(png), "--gif", str(gif)]
    assert main([*argv, "--frames", "4"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == {"file": str(png), "gif": str(gif)}
    image = matplotlib.image.imread(png)
    assert png.stat().st_size > 50_000 and image.shape[0] > 600 and image[..., :3].std() > 0.05
    with Image.open(gif) as frames:
        assert frames.n_frames == 4
    assert main(["viz", "grid", str(out), "--out", str(tmp_path / "default.png")]) == 0  # env 0, default step

    assert main(["viz", "grid", str(out), "--env", "2", "--out", str(tmp_path / "x.png")]) == 2
    assert "env=2 is out of range; allowed [0, 1]" in capsys.readouterr().err
    assert main(["viz", "grid", str(out), "--step", "8", "--out", str(tmp_path / "x.png")]) == 2
    assert "step=8 is out of range; allowed [0, 7]" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()


def test_viz_grid_needs_grids(tmp_path, capsys):
    out = tmp_path / "plain.npz"
    assert main(["rollout", "--policy", "hover", "--out", str(out), *SMALL]) == 0
    capsys.readouterr()
    assert main(["viz", "grid", str(out), "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "no grid maps" in err and "mad rollout --grids" in err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["rollout", "--grids", "--no-depth"], "--grids needs the depth camera"),
        (["rollout", "--grids", "render_depth=false"], "env.grid_maps=true needs the camera"),
        (["rollout", "--grids", "grid.voxel_size=0.3"], "integer multiple of grid.voxel_size"),
        (["rollout", "--scene", "jungle"], "scene.kind='jungle'"),
        (["rollout", "scene.n_obstacle=3"], "unknown config key 'scene.n_obstacle'"),
        (["rollout", "n_envs=0"], "env.n_envs=0 is out of range"),
        (["rollout", "notakeyvalue"], "must look like key=value"),
        (["rollout", "--steps", "0"], "steps must be a positive integer"),
    ],
)
def test_rollout_errors(tmp_path, capsys, argv, message):
    out = tmp_path / "x.npz"
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err
    assert "Traceback" not in err
    assert not out.exists()


def test_viz_errors(tmp_path, capsys):
    assert main(["viz", "rollout", str(tmp_path / "missing.npz"), "--out", str(tmp_path / "x.png")]) == 2
    assert "error: " in capsys.readouterr().err
    np.savez(tmp_path / "other.npz", x=np.zeros(2))
    assert main(["viz", "rollout", str(tmp_path / "other.npz"), "--out", str(tmp_path / "x.png")]) == 2
    assert "not a rollout" in capsys.readouterr().err


def test_usage_errors(capsys):
    assert main(["rollout", "--policy", "fly", "--out", "x.npz"]) == 2
    assert "invalid choice" in capsys.readouterr().err
    assert main([]) == 2
    assert main(["--help"]) == 0
    assert "rollout" in capsys.readouterr().out


def test_exit_status_of_module():
    result = subprocess.run([sys.executable, "-m", "mad.cli", "rollout"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and "--out" in result.stderr


def test_eval_flies_a_planner_baseline(tmp_path, capsys):
    """``mad eval planner:NAME`` scores a planner on the eval protocol: the privileged planner (true distances)
    crosses a sparse forest at 5 m/s in every episode (it succeeded in all of docs/planners.md's tuning flights)."""
    out = tmp_path / "planner.json"
    argv = ["eval", "planner:privileged", "--scene", "forest", "--sparsity", "30", "--max-speed", "5"]
    assert main([*argv, "--episodes", "2", "--out", str(out)]) == 0
    scores = json.loads(out.read_text())
    assert scores["planner"] == "privileged" and scores["scene"] == "forest" and scores["episodes"] == 2
    assert scores["success_rate"] == 1.0 and scores["max_speed"] == [5.0, 5.0]
    capsys.readouterr()
    assert main(["eval", "planner:nope"]) == 2
    assert "choose planner:privileged or planner:depth" in capsys.readouterr().err
    assert main(["eval", "planner:depth", "--latent", "mode"]) == 2
    assert "--latent applies to agents on a world model" in capsys.readouterr().err
