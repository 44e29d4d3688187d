# DreamerV3 baseline at paper scale (GPU): reconstructs depth instead of the maps.
extends: mad-dreamer/paper
env:
  grid_maps: false
model:
  target: depth
  depth_decoder: "off"
