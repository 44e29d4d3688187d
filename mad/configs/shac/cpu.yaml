# SHAC baseline on 2 CPU cores: 64 differentiable envs x 32-step horizons.
env:
  n_envs: 64
  differentiable: true
agent:
  horizon: 32
env_steps: 20000000
