# Test-sized DreamerV3 baseline: the tiny MAD-Dreamer reconstructing depth instead of the maps (no grid maps).
extends: mad-dreamer/tiny
env:
  grid_maps: false
model:
  target: depth
