# Test-sized MAD-Dreamer run (tests/algos): the tiny world model plus a small actor-critic.
extends: wm/tiny
agent:
  units: 64
  layers: 1
  starts: 32
  horizon: 8
  actor_lr: 0.001
  critic_lr: 0.001
env_steps: 2000
eval_every: 1000
eval_envs: 4
eval_steps: 40
