"""Occupancy F1 (inside visible voxels) of a world model's posterior and of the fusion reference, by steps into
the episode and by level band, on ``mad eval-wm``'s held-out flights (16 envs x 200 steps): does the model's map
degrade past the length of its training windows?

    python results/wm-cpu/f1_by_step.py CHECKPOINT {cluttered,forest} > by-steps.json
"""

import json
import sys

import torch

from mad.algos.checkpoints import load_world_model
from mad.algos.world_model_trainer import held_out_set
from mad.models.reconstruction import map_scores, steps_into_episode

path, scene = sys.argv[1], sys.argv[2]
torch.set_num_threads(1)
model, cfg = load_world_model(path)
seq = held_out_set(cfg, 16, 200, scene)
with torch.no_grad():
    posterior, _ = model.observe(seq, sample=False)
    is_first = seq["is_first"].clone()
    is_first[:, 0] = True
    since = steps_into_episode(is_first)
    levels = model.spaces.grid_shape[2]
    level = torch.arange(model.spaces.n_voxels) % levels
    out = {}
    for lo, hi in ((4, 32), (32, 64), (64, 128), (128, 200)):
        rows, steps = ((since >= lo) & (since < hi)).nonzero(as_tuple=True)
        occ = model.decode(posterior.feature[rows, steps], ("occupancy",))["occupancy"] > 0
        truth_o, truth_v = seq["occupancy"][rows, steps], seq["visibility"][rows, steps]
        fusion = seq["fusion"][rows, steps]
        row = {}
        for band, pick in (("all", level >= 0), ("L0-2", level < 3), ("L3-9", level >= 3)):
            for name, pred in (("model", occ), ("fusion", fusion)):
                s = map_scores(pred[:, pick], truth_v[:, pick], truth_o[:, pick], truth_v[:, pick])
                row[f"{name}_{band}"] = round(s["occupancy_f1"], 3)
        out[f"{lo}-{hi}"] = row
print(json.dumps({"checkpoint": path, "scene": scene, "by_steps": out}, indent=1))
