# MAD-Dreamer on 2 CPU cores: the cpu world model plus a 256-unit actor-critic imagining 256 x 16 steps per update.
# Departs from the paper's recipe (paper.yaml keeps it) where 2 cores showed the paper's settings do not learn in an
# hour; each change is measured in docs/agents.md.
extends: wm/cpu
# Task and reward (issue 23, docs/agents.md "Curriculum and progress reward"): 64 envs for 4x the parallel episodes
# (the same env steps per update), the cluttered scene without its side margin, walled so that leaving sideways ends
# the episode, a capped progress reward toward the target, a bonus for arriving and a success-driven obstacle-density
# curriculum.
env:
  n_envs: 64
  scene:
    side_margin: 0.0
    side_walls: true
  reward:
    exit: 5.0
    progress: 0.1
    progress_capped: true
    # +10 on the step that reaches the target (flights had settled 1-3 m short of it); adopted with agent.gamma below.
    arrival: 10.0
  curriculum:
    enabled: true
    raise_above: 0.5
    lower_below: 0.1
# Fine-tune the shipped world model trained on target-reaching flights instead of starting from scratch.
init_from: pretrained/mad-wm-cpu-target.pt
model:
  # Loss balance as DreamerV3's on depth (dreamer/cpu): in 60-minute cpu runs the grid terms summed ~1,000 nats per
  # entry against ~8 for the depth term, the weighted sensory term and the KL ~4-8. At grid weight 1 imagination
  # under-predicted climbing (gain 0.12-0.47 against 0.6-1.1) and the agent crashed; balanced, gains reached 0.6-1.2.
  grid_scale: 0.01
  # At x1 the 9-d sensory term (~0.01 nats) is lost beside the maps and imagined rewards ignore the actions.
  sensory_scale: 1000.0
  # Speed (docs/benchmarks.md, bench/train.py): no picture-only depth decoder (-7 % per update), and the forward
  # passes under bfloat16 autocast where the CPU multiplies bfloat16 natively (AMX: -35 % per update), float32
  # elsewhere (an AVX2-only CPU emulates it 15x slower), with the loss terms in float32.
  depth_decoder: "off"
  precision: auto
agent:
  units: 256
  layers: 2
  # Speed (issue 23, target 4): 48 imagination starts, not 256, with the 16-sequence batches below: one update
  # 0.41 s instead of 0.97 (bench/wm.py, one thread; 2.66x the updates/s of 794b37c in bench/train.py), and in the
  # default hour on both seeds the first arrivals came earlier (minutes 9-11 against 15) and the best agents
  # arrived more often held out (docs/agents.md, docs/benchmarks.md).
  starts: 48
  horizon: 16
  actor_lr: 0.0001
  critic_lr: 0.0001
  # Backpropagation through the learnt dynamics instead of REINFORCE: REINFORCE never reached the trivial task's
  # target on 2 cores; this gradient does, and it kept the 30-minute DreamerV3 airborne.
  actor_gradient: dynamics
  # A 100-step (3.3 s) discount horizon, PPO's, instead of DreamerV3's 333: with the arrival bonus and the walls-off
  # validation below, the default hour's best agents arrived in 39 / 30 % of held-out cluttered flights (seeds 0 / 1)
  # against 19 / 22 % (docs/agents.md "A shorter horizon, an arrival bonus").
  gamma: 0.99
  init_std: 0.1
  min_std: 0.05
  # Speed: start the imagination from the world-model batch's posteriors (DreamerV3) instead of filtering 256
  # fresh replay windows, and run the actor, critic and imagined rollouts under bfloat16 autocast where native.
  starts_from: batch
  precision: auto
# 16 world-model sequences per batch instead of wm/cpu's 24 (same length and replay ratio: more, smaller updates).
batch_size: 16
# Validation flights every 25 k env steps keep the best agent in best.pt: both seeds of this recipe peak (minutes
# 25-30) and then collapse as the curriculum raises the density. They fly without the training walls, as mad eval
# does: selected between walls, a seed-0 agent left the open arena sideways in 73 % of the held-out flights.
validation:
  every: 25000
  episodes: 32
  side_walls: false
# A prefill that flies about instead of hovering, the world model trained alone on it first, and a quarter of each
# batch ending in a crash so that the continuation head sees them. The replay keeps the whole run (the 1 M env-step
# budget, 2.2 GB) instead of wm/cpu's last 200 k entries: full at minute ~21, where every seed of the recipe peaked,
# it overwrote the wander prefill and the early flights, and the model's imagined climb fell to ~0.6 of the true
# one; kept, the default hour's best agents arrived in 38 / 38 / 23 % of held-out cluttered flights (seeds 0 / 1 /
# 2) against 39 / 30 / 9 % (docs/agents.md "A replay that keeps the whole hour").
prefill_behaviour: wander
pretrain_updates: 300
replay:
  capacity: 1000000
  terminal_fraction: 0.25
