# DreamerV3 baseline on 2 CPU cores: the cpu MAD-Dreamer reconstructing depth instead of the maps (same weights).
extends: mad-dreamer/cpu
env:
  grid_maps: false
model:
  target: depth
  depth_decoder: "off"
