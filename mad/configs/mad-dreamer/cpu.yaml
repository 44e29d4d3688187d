# MAD-Dreamer on 2 CPU cores: the cpu world model plus a 256-unit actor-critic imagining 256 x 16 steps per update.
extends: wm/cpu
agent:
  units: 256
  layers: 2
  starts: 256
  horizon: 16
  actor_lr: 0.0001
  critic_lr: 0.0001
