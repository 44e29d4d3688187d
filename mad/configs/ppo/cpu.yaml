# PPO baseline on 2 CPU cores: 64 envs x 32-step rollouts (2,048 transitions per update).
env:
  n_envs: 64
agent:
  rollout_steps: 32
  epochs: 4
  minibatches: 4
  lr: 0.0003
env_steps: 20000000
checkpoint_minutes: 10.0
