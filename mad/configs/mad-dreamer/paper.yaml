# MAD-Dreamer at paper scale (GPU): the paper world model plus DreamerV3-S actor-critic sizes.
extends: wm/paper
agent:
  units: 512
  layers: 2
  starts: 1024
  horizon: 16
