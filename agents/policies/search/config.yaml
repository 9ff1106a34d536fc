seed: 0
n_envs: 2
total_timesteps: 100000
torch_threads: 1
device: cpu
progress_bar: false
verbose: 0
out: runs/ppo/search
env:
  features: vfe
  checkpoint: null
  room_size:
  - 3.5
  - 3.5
  n_objects: 3
  max_steps: 100
  success_distance: 1.0
  success_reward: 10.0
  step_penalty: 0.01
  shaping_weight: 1.0
  collision_penalty: 0.0
  n_slots: 8
  include_depth: false
ppo:
  learning_rate: 0.0001
  target_kl: 0.03
  n_steps: 128
  batch_size: 64
  n_epochs: 5
  gamma: 0.99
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
bc:
  episodes: 300
  seed: 50000
  epochs: 100
  batch_size: 256
  learning_rate: 0.001
  vf_coef: 0.5
  critic_warmup_steps: 10000
  teacher:
    scan_turns: 12
eval:
  freq: 10000
  episodes: 20
  seed: 100000
  deterministic: false
checkpoint:
  freq: 10000
command: train_ppo.py --config configs/ppo/search.yaml progress_bar=false
