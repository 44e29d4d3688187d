# PPO at GPU scale: 1,024 envs x 32-step rollouts.
env:
  n_envs: 1024
  device: cuda
  compile: true
agent:
  rollout_steps: 32
  epochs: 4
  minibatches: 8
  units: 512
  cnn_channels: 32
  embed: 256
env_steps: 200000000
