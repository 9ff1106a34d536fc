# The large configuration (configs/tasks/multiroom.yaml) with a decision-level policy (agents/options.py):
# every decision picks STOP, EXPLORE (the nearest frontier), APPROACH landmark k or VIEW landmark k (a
# whole view of it from 2-3.2 m), and the frontier baseline's depth-built map and planner execute it for up
# to 20 env steps. Warm start: behaviour cloning of the frontier rule at the decision level
# (FrontierOptionTeacher: approach the most likely target landmark above belief 0.5, else explore; here
# half the time a VIEW of an unclassified landmark first), then PPO; total_timesteps and the PPO settings
# count decisions, not env steps.
#   python agents/train_ppo.py --config configs/ppo/multiroom_options.yaml [key=value ...] [--resume]
seed: 0
n_envs: 2                 # SubprocVecEnv (spawn): the machine has 2 cores
total_timesteps: 12000    # decisions (~10 env steps each)
torch_threads: 1
device: cpu
progress_bar: false
verbose: 0
out: runs/ppo/multiroom_options

task: multiroom          # configs/tasks/multiroom.yaml: the env section starts from its keys
env:
  features: vfe
  checkpoint: null        # the bundled procedural encoder
  # rewards (summed over each option's env steps) and the policy's inputs
  success_reward: 10.0
  step_penalty: 0.01
  shaping_weight: 1.0
  collision_penalty: 0.0
  n_slots: 8

options:
  max_option_steps: 20
  view_distance: [2.0, 3.2]

ppo:
  learning_rate: 3.0e-4
  target_kl: 0.03
  n_steps: 128            # decisions per env: 256 per update
  batch_size: 64
  n_epochs: 5
  gamma: 0.98             # per decision (~10 env steps)
  gae_lambda: 0.95
  clip_range: 0.1
  ent_coef: 0.01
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
    slot_codes: 8         # a code per slot, in slot order: the options name slots (agents/extractors.py)

bc:
  teacher_agent: frontier_options
  episodes: 48
  seed: 50000
  epochs: 400             # ~450 decisions: 4 batches an epoch
  batch_size: 128
  learning_rate: 1.0e-3
  vf_coef: 0.5
  critic_warmup_steps: 2000
  teacher:                # FrontierOptionTeacher: the frontier rule, and half the time a VIEW of an
    view_unclassified: true   # unclassified landmark nearby first (both choices shown in the same
    view_probability: 0.5     # states; RL sharpens them)

eval:
  freq: 5000
  episodes: 10
  seed: 100000
  deterministic: true

checkpoint:
  freq: 2500
