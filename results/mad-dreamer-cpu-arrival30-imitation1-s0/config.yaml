env:
  n_envs: 64
  device: cpu
  seed: 0
  scene:
    kind: cluttered
    n_obstacles: 30
    sparsity: 20.0
    tree_radius:
    - 0.35
    - 0.45
    length: 24.0
    width: 12.0
    side_margin: 0.0
    clearance: 1.5
    flight_height:
    - 1.0
    - 3.0
    ceiling: 8.0
    side_walls: true
    side_walls_probability: 1.0
    walkers: 0
    walker_speed:
    - 0.5
    - 1.5
    walker_radius:
    - 0.25
    - 0.35
    walker_height:
    - 3.0
    - 4.0
  dynamics:
    dt: 0.03333333333333333
    substeps: 1
    gravity: 9.81
    drag_range:
    - 0.3
    - 0.45
    lag_range:
    - 2.5
    - 2.7
    max_acc_xy: 20.0
    max_acc_z: 40.0
    heading_gain: 0.1
  camera:
    height: 18
    width: 32
    hfov_deg: 87.0
    vfov_deg: 58.0
    max_range: 5.0
    mount_offset:
    - 0.2
    - 0.0
    - 0.05
    mount_pitch_deg: 0.0
    jitter_deg:
    - 3.0
    - 5.0
    - 3.0
  reward:
    survival: 0.3
    collision: 5.0
    velocity: 0.06
    position: 0.5
    height: 0.2
    approach: 0.6
    avoid: 0.3
    jerk: 0.005
    exit: 5.0
    progress: 0.1
    progress_capped: true
    arrival: 30.0
    proximity: 0.0
    proximity_distance: 1.0
  render_depth: true
  max_speed:
  - 3.0
  - 6.0
  episode_time: 20.0
  success_radius: 0.5
  success_rule: arrival
  drone_radius: 0.2
  privileged_obstacles: 8
  differentiable: false
  compile: false
  grid_maps: true
  grid:
    x_range:
    - -3.0
    - 5.0
    y_range:
    - -4.0
    - 4.0
    z_range:
    - -2.0
    - 2.0
    voxel_size: 0.4
    free_on_no_return: true
    backend: auto
    history: exact
    history_cells: 3
    history_extent: 25.6
  reference_maps: false
  curriculum:
    enabled: true
    start: 0.0
    step: 0.05
    window: 64
    raise_above: 0.5
    lower_below: 0.1
    obstacles:
    - 0.1
    - 1.0
    speed:
    - 0.5
    - 1.0
    best_headroom: null
  sync_free: null
model:
  target: grids
  sensory_encoder: true
  sensory_decoder: attached
  task_agnostic: false
  depth_decoder: 'off'
  deter: 256
  groups: 16
  classes: 16
  units: 256
  layers: 2
  grid_head: conv
  grid_units: 256
  grid_channels: 32
  grid_stages: 2
  cnn_channels: 16
  cnn_stages: 3
  embed: 256
  sensory_embed: 64
  encoder: cnn
  precision: auto
  unimix: 0.01
  reward_bins: 255
  kl_dynamics: 0.5
  kl_representation: 0.1
  free_bits: 1.0
  recon_scale: 1.0
  grid_scale: 0.01
  sensory_scale: 1000.0
  occupancy_positive_weight: 3.0
  occupancy_level_weights: []
  termination_weight: 1.0
  open_loop_weight: 0.0
  open_loop_horizon: 16
  open_loop_stride: 4
  lr: 0.001
  eps: 1.0e-08
  grad_clip: 1000.0
replay:
  capacity: 1000000
  terminal_fraction: 0.25
behaviour: actor
seed: 0
env_steps: 400000
prefill: 5000
batch_size: 16
sequence_length: 24
replay_ratio: 4.0
eval_every: 20000
eval_envs: 8
eval_steps: 150
context: 4
horizon: 16
checkpoint_minutes: 10.0
time_limit_minutes: 60.0
log_every: 50
save_replay: true
tensorboard: true
init_from: pretrained/mad-wm-cpu-target.pt
lr_decay:
  start: 0
  end: 0
  final: 1.0
agent:
  units: 256
  layers: 2
  context: 4
  horizon: 16
  starts: 48
  starts_from: batch
  gamma: 0.99
  lam: 0.95
  actor_lr: 0.0001
  critic_lr: 0.0001
  entropy: 0.0003
  slow_critic_mix: 0.02
  slow_regulariser: 1.0
  return_decay: 0.99
  min_std: 0.05
  max_std: 1.0
  init_std: 0.1
  actor_gradient: dynamics
  continuation_gradient: false
  reinforce_mix: 0.0
  grad_clip: 100.0
  eps: 1.0e-05
  precision: auto
prefill_behaviour: wander
pretrain_updates: 300
validation:
  every: 25000
  episodes: 32
  side_walls: false
  scenes: []
imitation:
  weight: 1.0
  every: 2
  planner:
    horizon: 2.0
    sample_dt: 0.1
    yaw_span_deg: 75.0
    yaw_step_deg: 10.0
    pitch_deg:
    - -15.0
    - 0.0
    - 15.0
    speed_fractions:
    - 1.0
    - 0.6
    - 0.3
    safety_margin: 0.15
    comfort_margin: 0.6
    goal_weight: 1.0
    clearance_weight: 2.0
    smooth_weight: 0.2
    tracking_gain: 2.0
    min_height: 0.4
    ceiling_margin: 0.4
    voxel: 0.2
    sensing_speed_limit: true
