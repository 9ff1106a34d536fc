# VFE on ModelNet10 (official train split, 12 views). Build the data file first:
#   python -m vfe.data build --source modelnet --root ROOT --views 12 --out data/modelnet10_12v.npz
# then `python -m vfe.train --config configs/vae/modelnet10.yaml [key=value ...]`.
# Every choice is made on the validation split (data.val: val, a seeded 10 % of each class's train
# models held out by object; vfe/splits.py); the test split is read once per reported run with
# `python -m vfe.evaluate`. What was measured with which values: docs/results/model.md.
# The bundled `modelnet10` checkpoint's own recipe is in vfe/checkpoints/modelnet10/command.txt.
model:
  dropout: 0.2
loss:
  kl_weight: 1.0
  rc_weight: 0.002        # L^rc is a sum over 32³ voxels; see docs/results/model.md for the balance
  rg_weight: 1.0
  delta: {class: 6.0, instance: 3.0, viewpoint: 3.0, translation: 3.0}
  recon_logit_clip: 7.0
  rg_instance: batch
  free_bits: {instance: 4.0}  # nats per instance dimension free of KL cost (2.0 before session 15; validation: docs/results/modelnet10_study.md)
  # rg_mode: {class: spread}  # hold the mean class-prior distance at δ^c instead of every pair (not pinned;
  #                           # the bundle kept the paper's hinge: docs/results/modelnet10_study.md)
train:
  epochs: 10              # the bundled run's length (its first 2 epochs ran on a 12-epoch cosine: command.txt)
  batch_size: 32          # per rank: under torchrun --nproc_per_node=2 the total batch is 64
  lr: 0.001
  lr_schedule: cosine
  lr_min: 1.0e-5
  augment_translation: true   # a fresh l^t per sample per epoch, as the paper
  seed: 0
  time_budget_s: null
  bf16: auto              # bf16 only on CPUs with native bf16 (vfe/runtime.py)
  channels_last: auto
  num_threads: null
  log_every: 20
  out_dir: runs/vae/modelnet10
data:
  path: data/modelnet10_12v.npz
  val: val
  val_fraction: 0.1
  val_seed: 0
  val_max_samples: 2000
  use_noisy: true
