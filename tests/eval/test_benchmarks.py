"""The benchmarks: fixed scenes shared by every method and speed, one JSON per cell that is skipped once written,
tables, figures and the report rebuilt from the JSON alone, planners behind the same command."""

from __future__ import annotations

import json

import pytest
import torch

from mad.cli import main
from mad.config import ConfigError
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.envs.policies import make_policy
from mad.eval.benchmark_plots import plot_forest_speed, plot_forest_success
from mad.eval.benchmark_report import write_report
from mad.eval.benchmarks import (
    BENCHMARKS,
    Method,
    cell_path,
    corridor_cell_config,
    dynamic_cell_config,
    forest_cell_config,
    load_cells,
    run_benchmark,
    table,
)

BASE = NavigationConfig(render_depth=False)


def _scene_tensors(cfg: NavigationConfig) -> list[torch.Tensor]:
    env = NavigationEnv(cfg)
    env.reset()
    cylinders = env.scene.cylinders
    return [cylinders.center, cylinders.radius, cylinders.mask, env.scene.start, env.scene.target]


def test_every_speed_and_every_method_flies_the_same_forests():
    """A sparsity's scenes do not depend on the desired speed nor on the method's run config (its camera or its
    training scene); another sparsity has other forests; the arena has no side margin."""
    first = forest_cell_config(BASE, 20.0, 5.0, 6)
    other_speed = forest_cell_config(BASE, 20.0, 10.0, 6)
    trained_elsewhere = NavigationConfig(render_depth=False, seed=3)
    trained_elsewhere.scene.kind, trained_elsewhere.scene.side_margin = "cluttered", 3.0
    trained_elsewhere.scene.width, trained_elsewhere.scene.tree_radius = 20.0, (0.2, 0.3)
    other_method = forest_cell_config(trained_elsewhere, 20.0, 7.0, 6)
    reference = _scene_tensors(first)
    for cfg in (other_speed, other_method):
        assert all(torch.equal(a, b) for a, b in zip(reference, _scene_tensors(cfg), strict=True))
    assert first.scene.side_margin == 0.0 and first.max_speed == (5.0, 5.0) and first.success_rule == "arrival"
    denser = _scene_tensors(forest_cell_config(BASE, 10.0, 5.0, 6))
    assert denser[0].shape[1] > reference[0].shape[1]
    with pytest.raises(ConfigError, match="sparsity"):
        forest_cell_config(BASE, 1.0, 5.0, 6)
    with pytest.raises(ConfigError, match="scenes"):
        forest_cell_config(BASE, 20.0, 5.0, 0)


def test_cells_are_written_once_and_rebuilt_from_json(tmp_path):
    calls = []

    def straight(env):
        calls.append(env.n_envs)
        return make_policy("straight", env)

    method = Method("straight", straight, BASE, {"policy": "straight"})
    grid = BENCHMARKS["forest"].cells([[30.0], [3.0, 6.0]])
    records = run_benchmark("forest", [method], tmp_path, grid, scenes=3, progress=False)
    assert calls == [3, 3] and len(records) == 2
    path = cell_path(tmp_path, "forest", "straight", {"sparsity": 30.0, "speed": 6.0})
    assert path.name == "sparsity30_speed6.json"
    cell = json.loads(path.read_text())
    assert cell["method"] == "straight" and cell["policy"] == "straight" and cell["speed"] == 6.0
    assert cell["scenes"] == 3 and cell["episodes"] == 3.0
    rates = [cell[f"{k}_rate"] for k in ("success", "collision", "time_out", "out_of_arena")]
    assert sum(rates) == pytest.approx(1.0)
    run_benchmark("forest", [method], tmp_path, grid, scenes=3, progress=False)
    assert calls == [3, 3]  # both cells already there: nothing flown
    run_benchmark("forest", [method], tmp_path, grid[1:], scenes=3, force=True, progress=False)
    assert calls == [3, 3, 3]
    assert load_cells(tmp_path) == records
    text = table(records)
    assert "| 30 | " in text and "**straight**" in text
    assert plot_forest_success(records, tmp_path / "s.png").stat().st_size > 0
    assert plot_forest_speed(records, tmp_path / "v.png").stat().st_size > 0
    with pytest.raises(ConfigError, match="method name"):
        Method("bad/name", straight, BASE, {})


def test_cli_bench_forest_errors_name_the_flag(tmp_path, capsys):
    assert main(["bench", "forest", "--out", str(tmp_path)]) == 2
    assert "no forest cells" in capsys.readouterr().err
    assert main(["bench", "forest", "a.pt", "b.pt", "--name", "one", "--out", str(tmp_path)]) == 2
    assert "--name" in capsys.readouterr().err
    assert main(["bench", "corridor", "planner:ego", "--out", str(tmp_path)]) == 2
    assert "planner:privileged or planner:depth" in capsys.readouterr().err
    assert main(["bench", "dynamic", "planner:depth", "--walkers", "0", "--out", str(tmp_path)]) == 2
    assert "walkers" in capsys.readouterr().err
    assert main(["bench", "forest", "planner:depth", "--scenes", "0", "--out", str(tmp_path)]) == 2
    assert "scenes" in capsys.readouterr().err


def test_the_cli_axes_are_the_benchmarks():
    from mad.cli import BENCH

    assert {name: axes for name, (_, axes) in BENCH.items()} == {name: b.axes for name, b in BENCHMARKS.items()}


def test_corridor_and_dynamic_cells_share_their_scenes_across_methods_and_speeds():
    trained_elsewhere = NavigationConfig(render_depth=False, seed=3)
    trained_elsewhere.scene.kind, trained_elsewhere.scene.side_walls = "cluttered", True
    slow, fast = corridor_cell_config(BASE, 5.0, 4), corridor_cell_config(trained_elsewhere, 10.0, 4)
    boxes = [NavigationEnv(cfg) for cfg in (slow, fast)]
    for env in boxes:
        env.reset()
    assert torch.equal(boxes[0].scene.boxes.center, boxes[1].scene.boxes.center)
    assert slow.scene.kind == "corridor" and slow.episode_time == 30.0 and fast.max_speed == (10.0, 10.0)
    dynamic = dynamic_cell_config(trained_elsewhere, 8.0, 4)
    assert dynamic.scene.walkers == 8 and dynamic.scene.n_obstacles == 0 and not dynamic.scene.side_walls
    env = NavigationEnv(dynamic)
    env.reset()
    assert env.scene.cylinders.count == 8 and env.scene.walkers.count == 8
    tops = env.scene.cylinders.z_range[..., 1]
    assert torch.equal(tops, env.scene.arena_high[:, 2:3].expand_as(tops))  # no flying over a walker
    assert dynamic_cell_config(BASE, 8.0, 4).scene == dynamic.scene


def test_a_dynamic_cell_records_clearance_and_a_showcase_that_redraws(tmp_path):
    """The walkers' paths in the showcase follow their kinematics, the cell's smallest clearance is that of its
    episodes, and the report (tables, trajectory and avoidance figures) is written from the JSON alone."""
    method = Method("straight", lambda env: make_policy("straight", env), BASE, {"policy": "straight"})
    (record,) = run_benchmark("dynamic", [method], tmp_path, [{"walkers": 4.0}], scenes=3, progress=False)
    show = record["showcase"]
    assert len(show["walker_paths"]) == len(show["path"]) and len(show["walker_paths"][0]) == 4
    env = NavigationEnv(dynamic_cell_config(BASE, 4.0, 3))
    env.reset()
    later = env.scene.walkers.at(torch.full((3,), 10 * env.dt))[0][0]
    if len(show["path"]) > 10:
        assert torch.allclose(torch.tensor(show["walker_paths"][10]), later, atol=0.01)
    assert record["min_clearance"] <= record["min_clearance_mean"]
    assert show["outcome"] in ("success", "collision", "time_out", "out_of_arena")
    report = write_report(tmp_path)
    text = report.read_text()
    assert "## dynamic" in text and "min_clearance" in text and "mad bench dynamic" in text
    assert (tmp_path / "dynamic_trajectories.png").stat().st_size > 0
    assert (tmp_path / "dynamic_straight.png").stat().st_size > 0


def test_cli_bench_flies_a_planner_and_reports(tmp_path, capsys):
    out = str(tmp_path)
    assert main(["bench", "corridor", "planner:privileged", "--speed", "5", "--scenes", "2", "--out", out]) == 0
    cell = json.loads((tmp_path / "corridor" / "privileged-planner" / "speed5.json").read_text())
    assert cell["planner"] == "privileged" and cell["planner_config"]["horizon"] > 0
    assert cell["success_rate"] == 1.0  # a perfect map through the corridor
    assert (tmp_path / "corridor_trajectories.png").is_file()
    assert main(["report", out]) == 0
    assert "## corridor" in (tmp_path / "REPORT.md").read_text()
