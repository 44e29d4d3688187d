# DreamerV3 baseline on 2 CPU cores: the cpu MAD-Dreamer reconstructing depth instead of the maps (same weights).
extends: mad-dreamer/cpu
env:
  grid_maps: false
# No depth world model is shipped: DreamerV3 starts from scratch on the same task and reward.
init_from: ""
model:
  target: depth
  depth_decoder: "off"
