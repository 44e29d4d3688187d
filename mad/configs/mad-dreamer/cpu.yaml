# MAD-Dreamer on 2 CPU cores: the cpu world model plus a 256-unit actor-critic imagining 256 x 16 steps per update.
extends: wm/cpu
model:
  # The grid terms sum ~1,500 nats per entry against ~0.3 for the 9-d sensory vector: unweighted, the latent keeps
  # the map and loses the velocity (0.57 m/s error), and imagined rewards ignore the actions. x100 restores both.
  sensory_scale: 100.0
agent:
  units: 256
  layers: 2
  starts: 256
  horizon: 16
  actor_lr: 0.0001
  critic_lr: 0.0001
