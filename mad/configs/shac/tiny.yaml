# Test-sized SHAC run (tests/algos): seconds on one core.
env:
  n_envs: 8
  differentiable: true
agent:
  horizon: 8
  critic_iterations: 2
  critic_minibatches: 2
  units: 32
  layers: 1
  cnn_channels: 4
  embed: 32
env_steps: 512
tensorboard: false
