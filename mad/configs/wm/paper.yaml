# DreamerV3-S-like model and batch (GRU 512, 32x32 latents, 512-unit MLPs, 16 x 64 batches): for a GPU.
env:
  n_envs: 256
  grid_maps: true
  device: cuda
  compile: true
model:
  deter: 512
  groups: 32
  classes: 32
  units: 512
  layers: 2
  grid_units: 512
  cnn_channels: 32
  embed: 512
  sensory_embed: 128
  depth_decoder: detached
  lr: 0.0001
replay:
  capacity: 2000000
env_steps: 20000000
prefill: 50000
batch_size: 16
sequence_length: 64
replay_ratio: 4.0
eval_every: 500000
eval_envs: 64
eval_steps: 300
checkpoint_minutes: 10.0
