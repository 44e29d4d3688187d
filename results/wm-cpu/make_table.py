"""Per-level occupancy F1 tables of the world models in this folder (Markdown), from their `mad eval-wm` JSON.

    python results/wm-cpu/make_table.py        # prints the tables of README.md

Each ``<model>-<scene>.json`` is one model scored on one scene's held-out flights; the references (classical
fusion with and without the ground plane, the previous step's true map as the ceiling) come from the same file.
"""

from __future__ import annotations

import json
from pathlib import Path

HERE = Path(__file__).resolve().parent
MODELS = {  # file prefix -> row label
    "agnostic-1h": "task-agnostic, CNN encoder, 1 h",
    "agnostic-final": "task-agnostic, CNN encoder",
    "lifted-1h": "task-agnostic, lifted encoder, 1 h",
    "lifted-final": "task-agnostic, lifted encoder (`pretrained/mad-wm-cpu.pt`)",
    "lifted-pw8": "the same from 81 min with `model.occupancy_positive_weight=8`",
    "lifted-190": "the same trained on to 190 min (the control of the next row)",
    "lifted-levels": "the same from 130 min with level weights `model.occupancy_level_weights=[1,1,1,2,3,4,5,6,7,8]`",
    "lifted-250": "the 190-min run trained on to 250 min (the control of the next row)",
    "lifted-seq128": "the same from 190 min on 128-step windows (`sequence_length=128 batch_size=6`)",
    "lifted-seq128-280": "the 128-step run trained on to 280 min (the machine was lost there)",
    "lifted-seq200-280": "the same forked at 250 min onto 200-step windows (`sequence_length=200 batch_size=4`)",
    "lifted-1000": "task-agnostic, lifted encoder, at 1,000 updates",
    "lifted32-1000": "the same with 32 x 32 latents (`model.groups=32 model.classes=32`), at 1,000 updates",
    "target-final": "target velocity, CNN encoder (`pretrained/mad-wm-cpu-target.pt`)",
    "lifted-target-final": "target velocity, lifted encoder",
}
REFERENCES = {"fusion": "fusion reference", "fusion_no_ground": "fusion without ground", "last_frame": "ceiling"}


def _row(label: str, overall: float, levels: list[float]) -> str:
    return f"| {label} | **{overall:.3f}** | " + " | ".join(f"{v:.2f}" for v in levels) + " |"


def table(scene: str) -> str:
    rows, reference = [], None
    for prefix, label in MODELS.items():
        path = HERE / f"{prefix}-{scene}.json"
        if not path.is_file():
            continue
        scores = json.loads(path.read_text())
        posterior = scores["posterior"]
        if "updates" in scores:
            label += f" ({scores['updates']:,} updates, {scores['train_seconds'] / 60:.0f} min)"
        rows.append(_row(label, posterior["occupancy_f1"], scores["posterior_occupancy_f1_by_level"]))
        reference = reference or scores
    if reference is None:
        return ""
    posterior = reference["posterior"]
    overall = {
        "fusion": posterior["reference/fusion_f1"],
        "fusion_no_ground": posterior["reference/fusion_no_ground_f1"],
        "last_frame": posterior["baseline/last_frame_occupancy_f1"],
    }
    for name, label in REFERENCES.items():
        rows.append(_row(label, overall[name], reference["reference_occupancy_f1_by_level"][name]))
    levels = len(reference["posterior_occupancy_f1_by_level"])
    header = "| " + scene + " | overall | " + " | ".join(f"L{z}" for z in range(levels)) + " |"
    return "\n".join([header, "|---|---:|" + "---:|" * levels, *rows])


if __name__ == "__main__":
    for scene in ("cluttered", "forest"):
        print(table(scene) + "\n")
