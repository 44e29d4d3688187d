# Test-sized world-model run: about a minute on one core (the learning test in tests/algos).
env:
  n_envs: 4
  grid_maps: true
model:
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
env_steps: 2000
prefill: 200
batch_size: 4
sequence_length: 16
replay_ratio: 24.0
eval_every: 400
eval_envs: 8
eval_steps: 60
log_every: 5
checkpoint_minutes: 10.0
tensorboard: false
