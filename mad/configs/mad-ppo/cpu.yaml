# MAD-PPO on 2 CPU cores: the cpu PPO with the cpu world model (task-agnostic) trained alongside.
extends: ppo/cpu
env:
  n_envs: 32
  grid_maps: true
mad:
  model:
    task_agnostic: true
    deter: 256
    groups: 16
    classes: 16
    units: 256
    layers: 2
    grid_head: conv
    grid_channels: 32
    cnn_channels: 16
    embed: 256
    sensory_embed: 64
    lr: 0.001
    occupancy_positive_weight: 3.0
  replay:
    capacity: 100000
  batch_size: 24
  sequence_length: 24
  replay_ratio: 1.0
