# PPO warm-started by behaviour cloning of the scan-first scripted heuristic (agents/imitation.py),
# then RL fine-tuning: the recipe of the shipped agent (agents/policies/search/). Same env as
# default.yaml.
#   python agents/train_ppo.py --config configs/ppo/search.yaml [key=value ...]
# Every hyper-parameter of agents/train_ppo.py is here; dotted key=value overrides any of them.
seed: 0
n_envs: 2                 # SubprocVecEnv (spawn) when > 1, DummyVecEnv when 1
total_timesteps: 100000
torch_threads: 1          # per process (main + each worker): the machine has 2 cores
device: cpu
progress_bar: true        # SB3's (needs tqdm + rich; switched off with a note if missing)
verbose: 0
out: runs/ppo/search

# VFEObjectSearch-v0 arguments (vfe_env.EnvConfig); split is set by the script (train / eval).
# The env defaults (6x6 m, 5 objects, 500 steps) are too hard for a 10-minute budget: a 3.5 m room
# with 3 objects keeps the target within a few metres (mean geodesic start distance ~1.2 m beyond the
# 1 m success radius), and 100 steps is ~4x what a direct path needs. In so small a room approaching
# any object often succeeds: features=geometry learnt about as well as oracle here (0.45 vs 0.40 eval
# success at 50k steps), so compare features with more objects / a larger room and a larger budget.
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
  learning_rate: 1.0e-4   # fine-tuning: lower than default.yaml's 5e-4
  target_kl: 0.03         # stop an update's epochs early if the policy moves further (guards the clone)
  n_steps: 128            # per env: 256 transitions per update with 2 envs (~200 updates in the budget)
  batch_size: 64
  n_epochs: 5
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.1
  ent_coef: 0.005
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
  episodes: 300           # teacher (HeuristicAgent) episodes on the training split
  seed: 50000             # their seeds: seed + i (the eval episodes use eval.seed + i)
  epochs: 100
  batch_size: 256
  learning_rate: 1.0e-3
  vf_coef: 0.5            # weight of the critic's regression on the teacher's discounted returns
  critic_warmup_steps: 10000  # PPO steps with the actor frozen (only the value head learns) after BC
  teacher:                # HeuristicAgent keyword arguments: the scan-first variant (baselines.heuristic_scan)
    scan_turns: 12

eval:                     # on split="eval" (unseen object instances), same seeded episodes each time
  freq: 10000             # env steps between evaluations (plus one at the start and one at the end)
  episodes: 20
  seed: 100000
  deterministic: false    # sample actions (seeded per episode), as Habitat's PPO evaluation does: an
                          # under-trained argmax policy tends to push into a wall for the whole episode

checkpoint:
  freq: 10000             # env steps between checkpoints (checkpoints/ppo_<steps>_steps.zip)
