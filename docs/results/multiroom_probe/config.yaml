seed: 0
n_envs: 2
total_timesteps: 300000
torch_threads: 1
device: cpu
progress_bar: false
verbose: 0
out: runs/ppo/multiroom
env:
  features: vfe
  checkpoint: null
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
  success_reward: 10.0
  step_penalty: 0.01
  shaping_weight: 1.0
  collision_penalty: 0.0
  n_slots: 8
  include_map: true
  map_size: 48
  map_cell: 0.25
ppo:
  learning_rate: 0.0001
  target_kl: 0.03
  n_steps: 256
  batch_size: 128
  n_epochs: 5
  gamma: 0.995
  gae_lambda: 0.95
  clip_range: 0.1
  ent_coef: 0.005
  vf_coef: 0.5
  max_grad_norm: 0.5
policy:
  net_arch:
    pi:
    - 64
    vf:
    - 64
  activation: Tanh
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
    map_channels:
    - 16
    - 32
    - 32
    map_dim: 64
bc:
  teacher_agent: frontier
  episodes: 100
  seed: 50000
  epochs: 60
  batch_size: 256
  learning_rate: 0.001
  vf_coef: 0.5
  critic_warmup_steps: 20000
  teacher: {}
eval:
  freq: 50000
  episodes: 10
  seed: 100000
  deterministic: false
checkpoint:
  freq: 25000
command: train_ppo.py --config configs/ppo/multiroom.yaml total_timesteps=300000 bc.episodes=100
  progress_bar=false
