"""The forest benchmark: fixed scenes shared by every method and speed, one JSON per cell that is skipped once
written, and tables and figures rebuilt from the JSON alone."""

from __future__ import annotations

import json

import pytest
import torch

from mad.cli import main
from mad.config import ConfigError
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.envs.policies import make_policy
from mad.eval.benchmark_plots import plot_forest_speed, plot_forest_success
from mad.eval.benchmarks import Method, cell_path, forest_cell_config, load_cells, run_forest, table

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
    records = run_forest([method], tmp_path, sparsities=[30.0], speeds=[3.0, 6.0], scenes=3, progress=False)
    assert calls == [3, 3] and len(records) == 2
    path = cell_path(tmp_path, "forest", "straight", 30.0, 6.0)
    cell = json.loads(path.read_text())
    assert cell["method"] == "straight" and cell["policy"] == "straight" and cell["speed"] == 6.0
    assert cell["scenes"] == 3 and cell["episodes"] == 3.0
    rates = [cell[f"{k}_rate"] for k in ("success", "collision", "time_out", "out_of_arena")]
    assert sum(rates) == pytest.approx(1.0)
    run_forest([method], tmp_path, sparsities=[30.0], speeds=[3.0, 6.0], scenes=3, progress=False)
    assert calls == [3, 3]  # both cells already there: nothing flown
    run_forest([method], tmp_path, sparsities=[30.0], speeds=[6.0], scenes=3, force=True, progress=False)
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
