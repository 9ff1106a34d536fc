seed: 0
n_envs: 1
total_timesteps: 40000
torch_threads: 1
device: cpu
progress_bar: false
verbose: 0
out: runs/ppo/multiroom_pointer
task: multiroom
env:
  room_size:
  - 10.0
  - 8.0
  layout: grid
  room_grid:
  - 2
  - 2
  door_width: 1.0
  wall_thickness: 0.1
  n_objects: 10
  placement: all
  near_distractors: 2
  target_hidden: true
  max_steps: 500
  success_distance: 1.0
  include_depth: true
  robot:
    forward_step: 0.25
    turn_angle: 30.0
  features: vfe
  checkpoint: null
  success_reward: 10.0
  step_penalty: 0.01
  shaping_weight: 1.0
  collision_penalty: 0.0
  n_slots: 8
  include_time: true
options:
  max_option_steps: 20
  view_distance:
  - 2.0
  - 3.2
  interrupt_delta: 0.1
  relaxed_inflation: 0.0
ppo:
  learning_rate: 0.0003
  target_kl: 0.03
  n_steps: 128
  batch_size: 64
  n_epochs: 5
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.1
  ent_coef: 0.0
  vf_coef: 0.5
  max_grad_norm: 0.5
policy:
  net_arch:
    pi:
    - 64
    vf:
    - 64
  activation: Tanh
  teacher_prior:
    prior_logit: 4.0
    belief_threshold: 0.5
    pointer: true
  extractor:
    features_dim: 128
    phi_hidden:
    - 64
    - 64
    context_hidden:
    - 32
    target_pool: true
    position_scale: 3.0
    feature_scale: 5.0
    cnn_channels:
    - 8
    - 16
    cnn_dim: 32
    slot_codes: 8
bc:
  episodes: 0
  critic_warmup_steps: 2000
eval:
  freq: 5000
  episodes: 10
  seed: 100000
  deterministic: true
checkpoint:
  freq: 2500
command: train_ppo.py --config configs/ppo/multiroom_pointer.yaml n_envs=1
