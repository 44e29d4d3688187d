# Test-sized world-model run: seconds on 2 cores.
env:
  n_envs: 4
  grid_maps: true
model:
  deter: 32
  groups: 4
  classes: 4
  units: 32
  layers: 1
  grid_units: 32
  cnn_channels: 4
  embed: 32
  sensory_embed: 16
  lr: 0.001
replay:
  capacity: 4000
env_steps: 400
prefill: 200
batch_size: 4
sequence_length: 16
replay_ratio: 4.0
eval_every: 200
eval_envs: 2
eval_steps: 40
log_every: 5
checkpoint_minutes: 10.0
