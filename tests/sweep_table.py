"""Per-seed table of a learning-test sweep: ``python tests/sweep_table.py sweep.jsonl`` (see conftest.py)."""

from __future__ import annotations

import json
import re
import sys
from collections import defaultdict
from pathlib import Path

FIGURES = {  # (key in the record, format) of the figures each kind of learning test asserts on
    "agent": [("success_rate", "{:.2f}"), ("final_distance", "{:.2f}"), ("reward_per_step", "{:.3f}")],
    "maps": [
        ("occupancy_f1", "{:.3f}"),
        ("occupancy_average_precision", "{:.3f}"),
        ("visibility_iou", "{:.3f}"),
        ("velocity_error", "{:.3f}"),
    ],
}


def describe(record: dict) -> str:
    before, after = record["before"], record["after"]
    if not isinstance(after, dict):  # the known imagined problem: alignment and mean return of the first / last 20
        returns = f"{record['first_return']:.1f} -> {record['last_return']:.1f}"
        return f"alignment {before:.2f} -> {after:.2f}, return {returns}"
    kind = "maps" if "occupancy_f1" in after else "agent"
    figures = [(k, fmt) for k, fmt in FIGURES[kind] if k in before and k in after]  # older logs lack newer keys
    return ", ".join(f"{k} {fmt.format(before[k])} -> {fmt.format(after[k])}" for k, fmt in figures)


def main(paths: list[str]) -> None:
    rows = defaultdict(list)
    for path in paths:
        for line in Path(path).read_text().splitlines():
            record = json.loads(line)
            seed = int(re.search(r"seed(\d+)", record["test"]).group(1))
            test = re.sub(r"seed\d+-?", "", record["test"].split("::")[-1]).replace("[]", "")
            rows[test].append((seed, describe(record)))
    for test, runs in sorted(rows.items()):
        print(test)
        for seed, text in sorted(runs):
            print(f"  seed {seed}: {text}")


if __name__ == "__main__":
    main(sys.argv[1:])
