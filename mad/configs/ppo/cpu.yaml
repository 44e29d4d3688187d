# PPO baseline on 2 CPU cores: 64 envs x 32-step rollouts (2,048 transitions per update). Learning rate 1e-3 and
# entropy bonus 0.01 as in the trivial-task learning test: with 3e-4 / 0.001 a 30-minute run settled on hovering.
# The log-std floor (std 0.135 of the half-range, 2.7 m/s^2): without it the jerk term drove the entropy to -4.9
# within 9 minutes and a 30-minute run hovered (0 % success); with it the run flew through the obstacles from
# minute 14 (28 % cluttered / 58 % forest held out; results/ppo-cpu-30min-floor, one seed).
env:
  n_envs: 64
agent:
  rollout_steps: 32
  epochs: 4
  minibatches: 4
  lr: 0.001
  entropy: 0.01
  min_log_std: -2.0
env_steps: 20000000
checkpoint_minutes: 10.0
