# PPO on VFEObjectSearch-v0 with Ray RLlib: the settings of configs/ppo/default.yaml on RLlib's engine.
#   python agents/train_rllib.py --config configs/rllib/default.yaml [key=value ...] [--address ADDR]
# Needs the scale extra (pip install -e ".[scale]"). Every key is checked: env = vfe_env.EnvConfig fields,
# ppo = PPOConfig.training arguments, env_runners = AlgorithmConfig.env_runners arguments.
seed: 0
total_timesteps: 50000
torch_threads: 1          # per process (driver/learner + each env runner)
out: runs/rllib/default

ray:
  address: null           # null: start a local Ray; "auto" or ray://host:10001 for an existing cluster
  num_cpus: null          # CPUs of the local Ray (null: all); each env runner takes one
  include_dashboard: false
  log_to_driver: false

# the same env as configs/ppo/default.yaml (split is set by the script: train / eval)
env:
  features: vfe           # "vfe" | "oracle" | "geometry"
  checkpoint: null
  room_size: [3.5, 3.5]
  n_objects: 3
  max_steps: 100
  success_distance: 1.0
  success_reward: 10.0
  step_penalty: 0.01
  shaping_weight: 1.0
  collision_penalty: 0.0
  n_slots: 8
  include_depth: false

env_runners:              # AlgorithmConfig.env_runners arguments
  num_env_runners: 2      # Ray actors stepping envs (SB3: n_envs SubprocVecEnv workers)
  num_envs_per_env_runner: 1
  num_cpus_per_env_runner: 1
  rollout_fragment_length: auto   # train_batch_size_per_learner / num_env_runners

learners:                 # AlgorithmConfig.learners arguments
  num_learners: 0         # 0: one learner in the driver process (as SB3); N: N learner actors (DDP)
  num_gpus_per_learner: 0 # 1: the learner(s) on a GPU (a cluster with GPUs)

ppo:                      # PPOConfig.training arguments, matched to the SB3 run's
  lr: 5.0e-4
  train_batch_size_per_learner: 256   # SB3: n_steps 128 x 2 envs
  minibatch_size: 64
  num_epochs: 10
  gamma: 0.99
  lambda_: 0.95
  clip_param: 0.2
  entropy_coeff: 0.01
  vf_loss_coeff: 0.5
  grad_clip: 0.5
  grad_clip_by: global_norm
  use_kl_loss: false      # SB3's PPO has no KL penalty
  vf_clip_param: 1.0e+6   # nor value clipping (clip_range_vf: null)

policy:                   # agents.rllib_model.LandmarkSetPPOModule
  net_arch: {pi: [64], vf: [64]}
  activation: Tanh
  ortho_init: true
  extractor:              # agents.extractors.LandmarkSetExtractor arguments
    features_dim: 128
    phi_hidden: [64, 64]
    context_hidden: [32]
    target_pool: true
    position_scale: 3.0
    feature_scale: 5.0
    cnn_channels: [8, 16]
    cnn_dim: 32

eval:                     # on split="eval", the same seeded episodes each time (as train_ppo.py)
  freq: 10000
  episodes: 20
  seed: 100000
  deterministic: false

checkpoint:
  freq: 10000             # env steps between checkpoints (checkpoints/step_<steps>)
