# Test-sized PPO run (tests/algos): seconds on one core.
env:
  n_envs: 8
agent:
  rollout_steps: 16
  epochs: 2
  minibatches: 2
  units: 32
  layers: 1
  cnn_channels: 4
  embed: 32
env_steps: 1024
log_every: 1
tensorboard: false
