# DreamerV3 baseline on 2 CPU cores: the cpu MAD-Dreamer reconstructing depth instead of the maps.
extends: mad-dreamer/cpu
env:
  grid_maps: false
model:
  target: depth
  depth_decoder: "off"
  sensory_scale: 1000.0  # the depth term is about a third of the grid terms (mad-dreamer/cpu)
