"""The paper's closed-loop navigation benchmarks as fixed grids of seeded episodes (``mad bench``).

- **forest** (paper Fig. 11): sparsity {10, 15, 20, 25, 30} m^2 per tree x desired max speed {5, ..., 10} m/s.
  The scenes of a sparsity come from one seed (``FOREST_SEED + sparsity``), so every method and every speed flies
  the same forests; no side margin (the way to the target leads through the trees).
- **corridor** (paper Fig. 12): the 5 m x 40 m corridor with irregularly spaced obstacles (``scene.kind=corridor``)
  at desired max speeds {5, 7, 10} m/s, seed ``CORRIDOR_SEED``, a 30 s limit (the corridor is 40 m long).
- **dynamic** (paper Fig. 13): an open arena (no static obstacle, no side margin) crossed by {4, 8, 16} walkers
  (:class:`mad.sim.scene.Walkers`: 0.5-1.5 m/s, straight or back and forth; columns from the ground to the arena
  top, so that flying over them is no way out) at 5 m/s desired, seed
  ``DYNAMIC_SEED + walkers``; what counts beside success is the smallest clearance kept (``min_clearance``).

Every cell flies ``scenes`` (20) episodes, one env per episode, with the method's own camera (5 m range in every
preset) and the ``arrival`` success rule, walls off. Each cell's scores are one JSON file,
``DIR/<benchmark>/<method>/<cell>.json`` (what ``mad eval`` prints, plus the cell's coordinates, the method's
source and a ``showcase``: the first episode's scene, path and, with walkers, their paths), so a grid can be filled
over several sessions, cells already present are skipped, and tables and figures regenerate from the JSON alone
(:func:`load_cells`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from mad.config import ConfigError, check_range
from mad.envs.curriculum import CurriculumConfig
from mad.envs.evaluation import Flights, episode_scores, fly_episodes
from mad.envs.navigation import NavigationConfig, NavigationEnv
from mad.envs.policies import Policy
from mad.eval.rollout import scene_fields
from mad.sim.scene import SceneConfig
from mad.utils.io import atomic_write, strict_json

FOREST_SPARSITIES = (10.0, 15.0, 20.0, 25.0, 30.0)
FOREST_SPEEDS = (5.0, 6.0, 7.0, 8.0, 9.0, 10.0)
FOREST_SEED = 7000
CORRIDOR_SPEEDS = (5.0, 7.0, 10.0)
CORRIDOR_SEED = 8000
CORRIDOR_TIME = 30.0
DYNAMIC_WALKERS = (4.0, 8.0, 16.0)
DYNAMIC_SPEED = 5.0
DYNAMIC_SEED = 8500
SCENES = 20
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


def _cell_env(base: NavigationConfig, scene: SceneConfig, speed: float, seed: int, scenes: int, **changes):
    """``base``'s camera and dynamics with a benchmark's scene (built from the defaults, never from the method's
    training scene, so that every method flies the same scenes), speed, seed and rules."""
    check_range("speed", speed, 0.1, 50.0)
    check_range("scenes", scenes, 1, 4096)
    return dataclasses.replace(
        base, n_envs=scenes, scene=scene, max_speed=(speed, speed), seed=seed, success_rule="arrival",
        grid_maps=False, reference_maps=False, differentiable=False, curriculum=CurriculumConfig(), **changes,
    )  # fmt: skip


def forest_seed(sparsity: float) -> int:
    return FOREST_SEED + round(sparsity)


def forest_cell_config(base: NavigationConfig, sparsity: float, speed: float, scenes: int) -> NavigationConfig:
    """The env of one forest cell."""
    check_range("sparsity", sparsity, 2.0, 1000.0)
    scene = SceneConfig(kind="forest", sparsity=sparsity, side_margin=0.0)
    return _cell_env(base, scene, speed, forest_seed(sparsity), scenes)


def corridor_cell_config(base: NavigationConfig, speed: float, scenes: int) -> NavigationConfig:
    """The env of one corridor cell."""
    scene = SceneConfig(kind="corridor")
    return _cell_env(base, scene, speed, CORRIDOR_SEED, scenes, episode_time=CORRIDOR_TIME)


def dynamic_cell_config(base: NavigationConfig, walkers: float, scenes: int) -> NavigationConfig:
    """The env of one dynamic-obstacle cell."""
    check_range("walkers", walkers, 1, 256)
    top = SceneConfig().ceiling  # walkers from the ground to the arena top: they cannot be overflown
    scene = SceneConfig(kind="cluttered", n_obstacles=0, side_margin=0.0, walkers=round(walkers),
                        walker_height=(top, top))  # fmt: skip
    return _cell_env(base, scene, DYNAMIC_SPEED, DYNAMIC_SEED + round(walkers), scenes)


@dataclass(frozen=True)
class Benchmark:
    """A grid of cells: the coordinate names, their default values, and the env of a cell."""

    name: str
    axes: tuple[str, ...]
    defaults: tuple[tuple[float, ...], ...]
    configure: Callable[..., NavigationConfig]  # (base env, *coordinates, scenes) -> the cell's env

    def cells(self, values: Iterable[Iterable[float] | None] | None = None) -> list[dict[str, float]]:
        """Every combination of the axes' values (``None`` for an axis: its defaults) as coordinate dicts."""
        values = list(values) if values is not None else [None] * len(self.axes)
        chosen = [tuple(float(v) for v in given) if given else default
                  for given, default in zip(values, self.defaults, strict=True)]  # fmt: skip
        grid = [{}]
        for axis, options in zip(self.axes, chosen, strict=True):
            grid = [{**cell, axis: value} for cell in grid for value in options]
        return grid


BENCHMARKS = {
    "forest": Benchmark("forest", ("sparsity", "speed"), (FOREST_SPARSITIES, FOREST_SPEEDS), forest_cell_config),
    "corridor": Benchmark("corridor", ("speed",), (CORRIDOR_SPEEDS,), corridor_cell_config),
    "dynamic": Benchmark("dynamic", ("walkers",), (DYNAMIC_WALKERS,), dynamic_cell_config),
}


def cell_name(cell: dict[str, float]) -> str:
    return "_".join(f"{axis}{value:g}" for axis, value in cell.items())


def cell_path(out_dir: Path, benchmark: str, method: str, cell: dict[str, float]) -> Path:
    return Path(out_dir) / benchmark / method / f"{cell_name(cell)}.json"


def run_benchmark(
    benchmark: str,
    methods: Iterable[Method],
    out_dir: Path,
    cells: list[dict[str, float]] | None = None,
    scenes: int = SCENES,
    force: bool = False,
    progress: bool | None = None,
) -> list[dict]:
    """Fly ``cells`` (default: the benchmark's whole grid) for every method, writing each cell's JSON (skipping
    cells already written unless ``force``); returns the records of those cells (read back from disk)."""
    spec = BENCHMARKS[benchmark]
    methods, cells = list(methods), cells if cells is not None else spec.cells()
    jobs = [(m, c) for m in methods for c in cells]
    todo = [(m, c) for m, c in jobs if force or not cell_path(out_dir, benchmark, m.name, c).is_file()]
    for method, cell in tqdm(todo, desc=f"{benchmark} cells", unit="cell", disable=_disabled(progress)):
        env_cfg = spec.configure(method.env, *cell.values(), scenes)
        flights = fly_episodes(env_cfg, method.policy, scenes, progress=False)
        scores = episode_scores(flights.records)
        record = {"benchmark": benchmark, "method": method.name, **method.source, **cell, "scenes": scenes,
                  "seed": env_cfg.seed, **scores, "showcase": showcase(flights, env_cfg)}  # fmt: skip
        data = (strict_json(record, indent=1) + "\n").encode()  # written atomically: a cell is whole or absent
        atomic_write(cell_path(out_dir, benchmark, method.name, cell), lambda f, data=data: f.write(data))
    return [json.loads(cell_path(out_dir, benchmark, m.name, c).read_text()) for m, c in jobs]


def showcase(flights: Flights, env_cfg: NavigationConfig, episode: int = 0) -> dict:
    """One episode for the figures: its scene (the rollout format's field names, one row), outcome, path (mm
    precision), the control period and drone radius, and, with walkers, their centres at every step of it (cm)."""
    scene = flights.scene.take(torch.tensor([episode]))
    out = {key: value.tolist() for key, value in scene_fields(scene).items()}
    path = flights.paths[episode]
    out["path"] = [[round(float(x), 3) for x in point] for point in path]
    out["dt"], out["drone_radius"] = env_cfg.dynamics.dt, env_cfg.drone_radius
    out["outcome"] = next(name for name in ("success", "collision", "out_of_arena", "time_out")
                          if bool(flights.records[name][episode]))  # fmt: skip
    if scene.walkers is not None:
        times = torch.arange(len(path), dtype=torch.float32) * env_cfg.dynamics.dt
        centres = torch.stack([scene.walkers.at(t[None])[0][0] for t in times])  # [steps + 1, M, 2]
        out["walker_paths"] = [[[round(float(x), 2) for x in xy] for xy in step] for step in centres]
    return out


def load_cells(out_dir: Path, benchmark: str = "forest") -> list[dict]:
    """Every cell JSON of ``benchmark`` under ``out_dir`` (all methods), sorted by method and coordinates."""
    records = [json.loads(p.read_text()) for p in sorted((Path(out_dir) / benchmark).glob("*/*.json"))]
    axes = BENCHMARKS[benchmark].axes
    return sorted(records, key=lambda r: (r["method"], *(r.get(a, 0.0) for a in axes)))


def table(records: list[dict], key: str = "success_rate") -> str:
    """A Markdown table per method of ``key`` over a two-axis grid (rows: the first axis, columns: the second),
    or one table of all methods over a one-axis grid; rates in %."""
    if not records:
        return ""
    axes = BENCHMARKS[records[0]["benchmark"]].axes
    lines = []
    if len(axes) == 1:
        (axis,) = axes
        values = sorted({r[axis] for r in records})
        lines += [f"{key} (columns: {axis})", ""]
        lines.append("| method | " + " | ".join(f"{v:g}" for v in values) + " |")
        lines.append("|---|" + "---:|" * len(values))
        for method in sorted({r["method"] for r in records}):
            value = {r[axis]: r.get(key) for r in records if r["method"] == method}
            lines.append(f"| {method} | " + " | ".join(_format(value.get(v), key) for v in values) + " |")
        return "\n".join([*lines, ""])
    rows, columns = axes
    for method in sorted({r["method"] for r in records}):
        mine = [r for r in records if r["method"] == method]
        row_values, column_values = sorted({r[rows] for r in mine}), sorted({r[columns] for r in mine})
        value = {(r[rows], r[columns]): r.get(key) for r in mine}
        lines += [f"**{method}** ({key}; rows: {rows}, columns: {columns})", ""]
        lines.append(f"| {rows} | " + " | ".join(f"{v:g}" for v in column_values) + " |")
        lines.append("|---|" + "---:|" * len(column_values))
        for s in row_values:
            lines.append(f"| {s:g} | " + " | ".join(_format(value.get((s, v)), key) for v in column_values) + " |")
        lines.append("")
    return "\n".join(lines)


def _format(value: float | None, key: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{100 * value:.0f}" if key.endswith("_rate") else f"{value:.2f}"


def _disabled(progress: bool | None) -> bool | None:
    return None if progress is None else not progress
