model:
  grid: 32
  z_class: 16
  z_instance: 16
  z_viewpoint: 8
  z_translation: 8
  n_classes: 10
  n_instances: 3928
  n_viewpoints: 24
  n_translations: 25
  enc_channels:
  - 8
  - 16
  - 32
  - 32
  - 32
  - 64
  - 64
  - 64
  - 128
  enc_strides:
  - 2
  - 2
  - 1
  - 1
  - 2
  - 1
  - 1
  - 2
  - 1
  enc_hidden: 128
  dec_hidden: 128
  dec_start_channels: 64
  dec_channels:
  - 64
  - 64
  - 64
  - 32
  - 32
  - 32
  - 16
  - 8
  - 1
  dec_strides:
  - 2
  - 1
  - 1
  - 2
  - 1
  - 1
  - 2
  - 1
  - 2
  bn_max_spatial: 8
  dropout: 0.2
  prior_hidden: 64
  occlusion_elevation_deg: null
loss:
  kl_weight: 1.0
  rc_weight: 0.002
  rg_weight: 1.0
  delta:
    class: 6.0
    instance: 3.0
    viewpoint: 3.0
    translation: 3.0
  recon_logit_clip: 7.0
  rg_instance: batch
  free_bits:
    instance: 4.0
train:
  epochs: 5
  batch_size: 32
  lr: 0.001
  lr_schedule: cosine
  lr_min: 1.0e-05
  init_from: null
  betas:
  - 0.9
  - 0.999
  weight_decay: 0.0
  augment_translation: true
  augment_mirror: 0.0
  augment_stretch: 1.15
  augment_cutout: 0.0
  class_balance: 0.0
  ema: 0.0
  seed: 0
  time_budget_s: 2280.0
  max_steps: null
  device: cpu
  bf16: auto
  channels_last: auto
  num_threads: null
  log_every: 20
  progress: false
  out_dir: runs/vae/s30_shift_24v
data:
  path: data/modelnet10_24v.npz
  val: val_shift
  val_fraction: 0.1
  val_seed: 0
  val_max_samples: 2000
  train_max_samples: null
  val_batch_size: 128
  use_noisy: true
