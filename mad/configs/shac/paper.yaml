# SHAC at GPU scale: 1,024 differentiable envs x 32-step horizons.
env:
  n_envs: 1024
  differentiable: true
  device: cuda
  compile: true
agent:
  horizon: 32
  units: 512
  cnn_channels: 32
  embed: 256
env_steps: 200000000
