# The pointer-head variant of multiroom_prior.yaml (session 19): the same residual over the frontier
# rule, with the learned head scoring every landmark slot by one shared MLP (agents/prior_policy.py,
# PointerHead), the executor's planner fallback (relaxed_inflation: the frontier_relaxed baseline's
# rule) and the time left as an input.
#   python agents/train_ppo.py --config configs/ppo/multiroom_pointer.yaml [key=value ...] [--resume]
seed: 0
n_envs: 2                 # SubprocVecEnv (spawn): the machine has 2 cores
total_timesteps: 40000    # decisions (~5 env steps each with interrupts)
torch_threads: 1
device: cpu
progress_bar: false
verbose: 0
out: runs/ppo/multiroom_pointer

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
  include_time: true      # obs["time_left"]: the time limit is part of the state (Pardo et al. 2018)

options:
  max_option_steps: 20
  view_distance: [2.0, 3.2]
  interrupt_delta: 0.1    # an option also ends on a new landmark or a 0.1 change of the best target belief
  relaxed_inflation: 0.0  # the planner fallback of the frontier_relaxed baseline (docs/results/agents.md, session 18)

ppo:
  learning_rate: 3.0e-4
  target_kl: 0.03
  n_steps: 128            # decisions per env: 256 per update
  batch_size: 64
  n_epochs: 5
  gamma: 0.99             # per decision (~5 env steps)
  gae_lambda: 0.95
  clip_range: 0.1
  ent_coef: 0.0           # exploration comes from the prior's softmax (the rule's option at e^5 : 1)
  vf_coef: 0.5
  max_grad_norm: 0.5

policy:
  net_arch: {pi: [64], vf: [64]}
  activation: Tanh
  teacher_prior:          # the frontier rule's option gets +prior_logit (agents/prior_policy.py)
    prior_logit: 4.0
    belief_threshold: 0.5
    pointer: true         # one scorer shared by the slots for APPROACH k / VIEW k (agents/prior_policy.py)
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
  episodes: 0             # no cloning: the prior is the rule
  critic_warmup_steps: 2000   # decisions with the actor frozen while the value head fits the rule's returns

eval:
  freq: 5000
  episodes: 10
  seed: 100000
  deterministic: true

checkpoint:
  freq: 2500
