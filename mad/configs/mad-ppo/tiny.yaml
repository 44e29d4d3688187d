# Test-sized MAD-PPO run: the tiny PPO with a tiny task-agnostic MAD trained alongside.
extends: ppo/tiny
env:
  grid_maps: true
mad:
  model:
    task_agnostic: true
    deter: 64
    groups: 4
    classes: 4
    units: 64
    layers: 1
    grid_units: 64
    cnn_channels: 4
    embed: 32
    sensory_embed: 16
    lr: 0.002
  replay:
    capacity: 4000
  prefill: 200
  batch_size: 4
  sequence_length: 16
  replay_ratio: 8.0
