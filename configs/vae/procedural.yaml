# VFE on the procedural furniture set (10 ModelNet10 classes, 12 views): `python -m vfe.data build`
# writes data/procedural_12v.npz. Model sizes: the VFEConfig defaults (≈1.6 M parameters, see
# vfe/model.py); grid and label counts are read from the data file.
model:
  dropout: 0.2
loss:
  # rc_weight: the balance of KL and the 32³-voxel sum L^rc; what each value gave: docs/results/model.md
  kl_weight: 1.0
  rc_weight: 0.01
  rg_weight: 1.0
  delta: {class: 6.0, instance: 3.0, viewpoint: 3.0, translation: 3.0}
  recon_logit_clip: 7.0
  rg_instance: batch
train:
  epochs: 30
  batch_size: 32          # per rank: under torchrun --nproc_per_node=2 the total batch is 64
  lr: 0.001
  seed: 0
  time_budget_s: null
  bf16: auto
  channels_last: auto
  num_threads: null
  log_every: 20
  out_dir: runs/vae/procedural
data:
  path: data/procedural_12v.npz
  val: test
  val_max_samples: 2000
  use_noisy: true
