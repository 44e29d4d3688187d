# MAD-Dreamer on 2 CPU cores: the cpu world model plus a 256-unit actor-critic imagining 256 x 16 steps per update.
# Departs from the paper's recipe (paper.yaml keeps it) where 2 cores showed the paper's settings do not learn in an
# hour; each change is measured in README, "Where the agents stand".
extends: wm/cpu
model:
  # The grid terms sum ~1,500 nats per entry against ~0.3 for the 9-d sensory vector: at x1 the latent keeps the map
  # and loses the velocity (0.57 m/s error) and imagined rewards ignore the actions; x100 still left 0.73 m/s after
  # 30 minutes. x3000 (the grids outweigh depth about 3x, and DreamerV3 needs x1000 on depth) is what the tiny
  # MAD-Dreamer reached the trivial task's target with.
  sensory_scale: 3000.0
agent:
  units: 256
  layers: 2
  starts: 256
  horizon: 16
  actor_lr: 0.0001
  critic_lr: 0.0001
  # Backpropagation through the learnt dynamics instead of REINFORCE: REINFORCE never reached the trivial task's
  # target on 2 cores; this gradient does, and it kept the 30-minute DreamerV3 airborne.
  actor_gradient: dynamics
  init_std: 0.1
  min_std: 0.05
# A prefill that flies about instead of hovering, the world model trained alone on it first, and a quarter of each
# batch ending in a crash so that the continuation head sees them.
prefill_behaviour: wander
pretrain_updates: 300
replay:
  terminal_fraction: 0.25
