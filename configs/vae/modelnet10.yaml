# VFE on ModelNet10 (official train/test split, 12 views): `python -m vfe.data build --source
# modelnet` writes data/modelnet10_12v.npz. Model sizes: the VFEConfig defaults (≈2.1 M parameters, see
# vfe/model.py); grid and label counts are read from the data file.
model:
  dropout: 0.2
loss:
  # The paper's weights are all 1, but its L^rc is a sum over 32³ voxels (~1e5 here) and drowns the
  # KL term: with kl_weight 1 the encoded μ^{sc} stay far from the class priors. Measured on 8000
  # procedural samples, 8 epochs, test-split validation: kl_weight 1 -> MLE accuracy 0.29, IoU 0.31
  # (0.13 after 4 epochs); kl_weight 30 -> MLE accuracy 0.70 (0.73 at epoch 7), IoU 0.30. 30 is that
  # measured compromise, not a tuned optimum.
  kl_weight: 30.0
  rc_weight: 1.0
  rg_weight: 1.0
  delta: {class: 6.0, instance: 3.0, viewpoint: 3.0, translation: 3.0}
  recon_logit_clip: 7.0
  rg_instance: batch
train:
  epochs: 20
  batch_size: 32          # per rank: under torchrun --nproc_per_node=2 the total batch is 64
  lr: 0.001
  seed: 0
  time_budget_s: null
  bf16: auto
  channels_last: auto
  num_threads: null
  log_every: 20
  out_dir: runs/vae/modelnet10
data:
  path: data/modelnet10_12v.npz
  val: test
  val_max_samples: 2000
  use_noisy: true
