# PPO on VFEObjectSearch-v0: the Quickstart job. ~10 min on a 2-core CPU, success well above random.
#   python agents/train_ppo.py --config configs/ppo/default.yaml [key=value ...]
# Every hyper-parameter of agents/train_ppo.py is here; dotted key=value overrides any of them.
seed: 0
n_envs: 2                 # SubprocVecEnv (spawn) when > 1, DummyVecEnv when 1
total_timesteps: 50000    # about 10 min on 2 cores (docs/results/agents.md)
torch_threads: 1          # per process (main + each worker): the machine has 2 cores
device: cpu
progress_bar: true        # SB3's (needs tqdm + rich; switched off with a note if missing)
verbose: 0
out: runs/ppo/default

# VFEObjectSearch-v0 arguments (vfe_env.EnvConfig); split is set by the script (train / eval).
# The env defaults (6x6 m, 5 objects, 500 steps) are too hard for a 10-minute budget: a 3.5 m room
# with 3 objects keeps the target within a few metres and 100 steps is ~4x what a direct path needs
# (what it gives, and why features are compared in larger rooms: docs/results/agents.md).
env:
  features: vfe           # "vfe" | "oracle" | "geometry"
  checkpoint: null        # null: the bundled encoder (vfe/checkpoints/procedural/model.pt)
  room_size: [3.5, 3.5]
  n_objects: 3
  max_steps: 100
  success_distance: 1.0
  success_reward: 10.0
  step_penalty: 0.01
  shaping_weight: 1.0     # reward += w * (previous - current geodesic distance)
  collision_penalty: 0.0
  n_slots: 8
  include_depth: false

ppo:                      # stable_baselines3.PPO keyword arguments
  learning_rate: 5.0e-4
  n_steps: 128            # per env: 256 transitions per update with 2 envs (~200 updates in the budget)
  batch_size: 64
  n_epochs: 10
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  ent_coef: 0.01
  vf_coef: 0.5
  max_grad_norm: 0.5

policy:
  net_arch: {pi: [64], vf: [64]}   # heads on top of the extractor
  activation: Tanh                 # torch.nn class name for the heads
  extractor:                       # agents.extractors.LandmarkSetExtractor arguments
    features_dim: 128
    phi_hidden: [64, 64]
    context_hidden: [32]
    target_pool: true
    position_scale: 3.0
    feature_scale: 5.0
    cnn_channels: [8, 16]
    cnn_dim: 32

bc:                       # behaviour-cloning warm start (agents/imitation.py); episodes 0 = off
  episodes: 0             # teacher (HeuristicAgent) episodes on the training split
  seed: 50000             # their seeds: seed + i (the eval episodes use eval.seed + i)
  epochs: 10
  batch_size: 256
  learning_rate: 1.0e-3
  vf_coef: 0.5            # weight of the critic's regression on the teacher's discounted returns
  critic_warmup_steps: 0  # PPO steps with the actor frozen (only the value head learns) after BC
  teacher: {}             # HeuristicAgent keyword arguments

eval:                     # on split="eval" (unseen object instances), same seeded episodes each time
  freq: 10000             # env steps between evaluations (plus one at the start and one at the end)
  episodes: 20
  seed: 100000
  deterministic: false    # sample actions (seeded per episode), as Habitat's PPO evaluation does: an
                          # under-trained argmax policy tends to push into a wall for the whole episode

checkpoint:
  freq: 10000             # env steps between checkpoints (checkpoints/ppo_<steps>_steps.zip)
