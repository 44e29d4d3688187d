# Trains usefully on 2 CPU cores within an hour (see README: world model).
env:
  n_envs: 16
  grid_maps: true
  compile: false
model:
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
  depth_decoder: detached
  lr: 0.001
  occupancy_positive_weight: 3.0
replay:
  capacity: 200000
env_steps: 1000000
prefill: 5000
batch_size: 24
sequence_length: 24
replay_ratio: 4.0
eval_every: 20000
eval_envs: 8
eval_steps: 150
checkpoint_minutes: 10.0
