"""Every benchmark's figures and one Markdown report from the cell JSON under a benchmark folder (``mad report``).

The report holds, per benchmark present (forest, corridor, dynamic), the setup, the tables of success, collision
and speed (and the completion time, the smallest clearance kept where they matter), the figures, and the
commands that fly each method's cells again (from the sources the cells record).
"""

from __future__ import annotations

from pathlib import Path

from mad.eval.benchmark_plots import plot_avoidance, plot_forest_speed, plot_forest_success, plot_trajectories
from mad.eval.benchmarks import BENCHMARKS, CORRIDOR_SEED, DYNAMIC_SEED, FOREST_SEED, load_cells, table

SHOWCASE_CELLS = {  # the cell whose first episode the trajectory figures show (the densest / a middle one)
    "forest": {"sparsity": 10.0, "speed": 7.0},
    "corridor": {"speed": 7.0},
    "dynamic": {"walkers": 8.0},
}
SETUP = {
    "forest": f"20 seeded forests per sparsity (seed {FOREST_SEED} + sparsity, the same for every method and desired "
    "speed), trees of radius 0.35-0.45 m, no side margin, target 3 m past the forest; camera range 5 m.",
    "corridor": f"20 seeded 5 m x 40 m corridors (seed {CORRIDOR_SEED}) with obstacles every 2.5-5 m, a 4 m "
    "ceiling, 30 s limit.",
    "dynamic": f"an open 24 m x 12 m arena (no static obstacle, no side margin) crossed by walkers, 0.5-1.5 m/s, "
    f"straight or back and forth (seed {DYNAMIC_SEED} + walkers), desired speed 5 m/s.",
}
TABLES = {
    "forest": ("success_rate", "collision_rate", "peak_speed_mean"),
    "corridor": ("success_rate", "collision_rate", "completion_time", "peak_speed_mean", "mean_speed"),
    "dynamic": ("success_rate", "collision_rate", "min_clearance", "min_clearance_mean"),
}


def _showcase_cell(benchmark: str, records: list[dict]) -> dict[str, float] | None:
    """The preferred showcase cell if some record there has a showcase, else the first cell that has one."""
    axes = BENCHMARKS[benchmark].axes
    with_showcase = [r for r in records if r.get("showcase")]
    if not with_showcase:
        return None
    preferred = SHOWCASE_CELLS[benchmark]
    if any(all(r.get(a) == v for a, v in preferred.items()) for r in with_showcase):
        return preferred
    return {axis: with_showcase[0][axis] for axis in axes}


def benchmark_figures(benchmark: str, records: list[dict], out_dir: Path) -> list[Path]:
    """Draw ``benchmark``'s figures from its cell records into ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    figures = []
    if benchmark == "forest":
        figures += [plot_forest_success(records, out_dir / "forest_success.png"),
                    plot_forest_speed(records, out_dir / "forest_speed.png")]  # fmt: skip
    cell = _showcase_cell(benchmark, records)
    if cell is not None:
        where = ", ".join(f"{axis} {value:g}" for axis, value in cell.items())
        title = f"{benchmark}, {where}: the first scene flown by every method"
        figures.append(plot_trajectories(records, out_dir / f"{benchmark}_trajectories.png", cell, title))
        if benchmark == "dynamic":
            for method in sorted({r["method"] for r in records if r.get("showcase")}):
                figures.append(plot_avoidance(records, out_dir / f"dynamic_{method}.png", cell, method))
    return figures


def _commands(benchmark: str, records: list[dict]) -> list[str]:
    """One ``mad bench`` command per method, from the sources its cells record."""
    lines = []
    for method in sorted({r["method"] for r in records}):
        record = next(r for r in records if r["method"] == method)
        target = f"planner:{record['planner']}" if "planner" in record else record.get("checkpoint", "?")
        latent = f" --latent {record['latent']}" if "latent" in record else ""
        lines.append(f"mad bench {benchmark} {target} --name {method}{latent} --out DIR")
    return lines


def write_report(out_dir: Path) -> Path:
    """Draw every benchmark's figures and write ``out_dir/REPORT.md``; returns its path."""
    out_dir = Path(out_dir)
    sections = ["# Navigation benchmarks", "",
                "Every table and figure here is rebuilt from the cell JSON under this folder by "
                f"`mad report {out_dir}`.",
                "Rates in %, speeds in m/s, times in s, clearances in m (the smallest gap between the drone sphere and "
                "an obstacle; below 0 a hit).", ""]  # fmt: skip
    found = False
    for benchmark in BENCHMARKS:
        records = load_cells(out_dir, benchmark) if (out_dir / benchmark).is_dir() else []
        if not records:
            continue
        found = True
        figures = benchmark_figures(benchmark, records, out_dir)
        methods = sorted({r["method"] for r in records})
        sections += [f"## {benchmark}", "", SETUP[benchmark], "",
                     f"Methods: {', '.join(methods)}; {len(records)} cells.", ""]  # fmt: skip
        for key in TABLES[benchmark]:
            sections += [table(records, key), ""]
        sections += [f"![{path.stem}]({path.name})" for path in figures] + [""]
        sections += ["Reproduce (cells present under DIR are skipped):", "", "```bash", *_commands(benchmark, records),
                     "```", ""]  # fmt: skip
    if not found:
        raise FileNotFoundError(f"{out_dir}: no benchmark cells (run mad bench first)")
    path = out_dir / "REPORT.md"
    path.write_text("\n".join(sections))
    return path
