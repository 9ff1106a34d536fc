# The large configuration (configs/tasks/multiroom.yaml: four rooms in 10 x 8 m, doorways, 10 objects
# with near-class distractors, a target hidden from the start, Habitat's 500 steps) with the map memory
# (include_map: the env's robot-centred occupancy crop, vfe_env/occupancy.py), warm-started by behaviour
# cloning of the frontier baseline (agents/frontier.py), then PPO.
#   python agents/train_ppo.py --config configs/ppo/multiroom.yaml [key=value ...] [--resume]
# tests/test_tasks.py checks that the env section holds the multiroom task's values.
seed: 0
n_envs: 2                 # SubprocVecEnv (spawn) when > 1: the machine has 2 cores
total_timesteps: 500000
torch_threads: 1
device: cpu
progress_bar: true
verbose: 0
out: runs/ppo/multiroom

task: multiroom          # configs/tasks/multiroom.yaml: the env section starts from its keys
env:
  features: vfe
  checkpoint: null        # the bundled procedural encoder
  # rewards and the policy's inputs
  success_reward: 10.0
  step_penalty: 0.01
  shaping_weight: 1.0
  collision_penalty: 0.0
  n_slots: 8
  include_map: true
  map_size: 48            # 48 x 0.25 m = 12 m around the robot: a room and its neighbours
  map_cell: 0.25

ppo:
  learning_rate: 1.0e-4
  target_kl: 0.03
  n_steps: 256            # per env: 512 transitions per update
  batch_size: 128
  n_epochs: 5
  gamma: 0.995            # 500-step episodes: a longer horizon than the small room's 0.99
  gae_lambda: 0.95
  clip_range: 0.1
  ent_coef: 0.005
  vf_coef: 0.5
  max_grad_norm: 0.5

policy:
  net_arch: {pi: [64], vf: [64]}
  activation: Tanh
  extractor:
    features_dim: 128
    phi_hidden: [64, 64]
    context_hidden: [32]
    target_pool: true
    position_scale: 3.0
    feature_scale: 5.0
    cnn_channels: [8, 16]
    cnn_dim: 32
    map_channels: [16, 32, 32]
    map_dim: 64

bc:
  teacher_agent: frontier
  episodes: 150
  seed: 50000
  epochs: 60
  batch_size: 256
  learning_rate: 1.0e-3
  vf_coef: 0.5
  critic_warmup_steps: 20000
  teacher: {}             # FrontierAgent keyword arguments (its defaults)

eval:
  freq: 50000
  episodes: 10
  seed: 100000
  deterministic: false

checkpoint:
  freq: 25000
