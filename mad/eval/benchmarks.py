"""The paper's closed-loop navigation benchmarks as fixed grids of seeded episodes (``mad bench``).

**Forest** (paper Fig. 11): sparsity {10, 15, 20, 25, 30} m^2 per tree x desired max speed {5, ..., 10} m/s,
``FOREST_SCENES`` (20) episodes per cell, one env per episode. The scenes of a sparsity come from one seed fixed
here (``FOREST_SEED + sparsity``), so every method and every speed flies the same 20 forests; the arena has no
side margin (the way to the target leads through the trees), the camera's range is the method's own (5 m in every
preset), and the success rule is ``arrival``.

Each cell's scores are one JSON file, ``DIR/forest/<method>/sparsity<S>_speed<V>.json`` (what ``mad eval``
prints, plus the cell's coordinates and the method's source), so a grid can be filled over several sessions, cells
already present are skipped, and figures regenerate from the JSON alone (:func:`load_cells`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from mad.config import ConfigError, check_range
from mad.envs.curriculum import CurriculumConfig
from mad.envs.evaluation import evaluate_policy
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.envs.policies import Policy
from mad.utils.io import atomic_write, strict_json

FOREST_SPARSITIES = (10.0, 15.0, 20.0, 25.0, 30.0)
FOREST_SPEEDS = (5.0, 6.0, 7.0, 8.0, 9.0, 10.0)
FOREST_SCENES = 20
FOREST_SEED = 7000
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


@dataclass
class Method:
    """A flyer of the benchmarks: its name (a folder name), ``policy(env) -> Policy``, the env config its policy
    needs (camera, grid, dynamics; the benchmark sets the scene, speeds, seed and rules), and where it came from."""

    name: str
    policy: Callable[[NavigationEnv], Policy]
    env: NavigationConfig
    source: dict

    def __post_init__(self) -> None:
        if not NAME_PATTERN.match(self.name):
            raise ConfigError(f"method name {self.name!r}: use letters, digits and . _ + - (it names a folder)")


def forest_seed(sparsity: float) -> int:
    return FOREST_SEED + round(sparsity)


def forest_cell_config(base: NavigationConfig, sparsity: float, speed: float, scenes: int) -> NavigationConfig:
    """The env of one forest cell: ``base``'s camera and dynamics, the benchmark's forest, speed and rules."""
    check_range("sparsity", sparsity, 2.0, 1000.0)
    check_range("speed", speed, 0.1, 50.0)
    check_range("scenes", scenes, 1, 4096)
    scene = dataclasses.replace(base.scene, kind="forest", sparsity=sparsity, side_margin=0.0, side_walls=False)
    return dataclasses.replace(
        base, n_envs=scenes, scene=scene, max_speed=(speed, speed), seed=forest_seed(sparsity),
        success_rule="arrival", grid_maps=False, reference_maps=False, differentiable=False,
        curriculum=CurriculumConfig(),
    )  # fmt: skip


def cell_path(out_dir: Path, benchmark: str, method: str, sparsity: float, speed: float) -> Path:
    return Path(out_dir) / benchmark / method / f"sparsity{sparsity:g}_speed{speed:g}.json"


def run_forest(
    methods: Iterable[Method],
    out_dir: Path,
    sparsities: Iterable[float] = FOREST_SPARSITIES,
    speeds: Iterable[float] = FOREST_SPEEDS,
    scenes: int = FOREST_SCENES,
    force: bool = False,
    progress: bool | None = None,
) -> list[dict]:
    """Fly the forest grid for every method, writing each cell's JSON (skipping cells already written unless
    ``force``); returns the records of all the grid's cells (read back from disk)."""
    methods, sparsities, speeds = list(methods), [float(s) for s in sparsities], [float(v) for v in speeds]
    cells = [(m, s, v) for m in methods for s in sparsities for v in speeds]
    todo = [(m, s, v) for m, s, v in cells if force or not cell_path(out_dir, "forest", m.name, s, v).is_file()]
    for method, sparsity, speed in tqdm(todo, desc="forest cells", unit="cell", disable=_disabled(progress)):
        env_cfg = forest_cell_config(method.env, sparsity, speed, scenes)
        scores = evaluate_policy(env_cfg, method.policy, scenes, progress=False)
        record = {"benchmark": "forest", "method": method.name, **method.source, "sparsity": sparsity,
                  "speed": speed, "scenes": scenes, "seed": env_cfg.seed, **scores}  # fmt: skip
        data = (strict_json(record, indent=1) + "\n").encode()  # written atomically: a cell is whole or absent
        path = cell_path(out_dir, "forest", method.name, sparsity, speed)
        atomic_write(path, lambda f, data=data: f.write(data))
    return [json.loads(cell_path(out_dir, "forest", m.name, s, v).read_text()) for m, s, v in cells]


def load_cells(out_dir: Path, benchmark: str = "forest") -> list[dict]:
    """Every cell JSON of ``benchmark`` under ``out_dir`` (all methods), sorted by method, sparsity, speed."""
    records = [json.loads(p.read_text()) for p in sorted((Path(out_dir) / benchmark).glob("*/*.json"))]
    return sorted(records, key=lambda r: (r["method"], r.get("sparsity", 0.0), r.get("speed", 0.0)))


def table(records: list[dict], key: str = "success_rate") -> str:
    """A Markdown table per method of ``key`` over sparsity (rows) x speed (columns); rates in %."""
    lines = []
    for method in sorted({r["method"] for r in records}):
        mine = [r for r in records if r["method"] == method]
        sparsities = sorted({r["sparsity"] for r in mine})
        speeds = sorted({r["speed"] for r in mine})
        value = {(r["sparsity"], r["speed"]): r[key] for r in mine}
        lines += [f"**{method}** ({key}; rows: m^2 per tree, columns: desired speed m/s)", ""]
        lines.append("| sparsity | " + " | ".join(f"{v:g}" for v in speeds) + " |")
        lines.append("|---|" + "---:|" * len(speeds))
        for s in sparsities:
            cells = [_format(value.get((s, v)), key) for v in speeds]
            lines.append(f"| {s:g} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def _format(value: float | None, key: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{100 * value:.0f}" if key.endswith("_rate") else f"{value:.2f}"


def _disabled(progress: bool | None) -> bool | None:
    return None if progress is None else not progress
