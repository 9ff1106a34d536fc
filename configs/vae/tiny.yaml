# Tiny VFE for tests and smoke runs: the real 32³ grid and 9+9 conv layers, a few channels each.
model:
  z_class: 4
  z_instance: 4
  z_viewpoint: 2
  z_translation: 2
  enc_channels: [4, 4, 8, 8, 8, 8, 8, 8, 16]
  enc_hidden: 32
  dec_hidden: 32
  dec_start_channels: 16
  dec_channels: [8, 8, 8, 8, 8, 8, 4, 4, 1]
  dropout: 0.0
  prior_hidden: 16
loss:
  delta: {class: 3.0, instance: 2.0, viewpoint: 2.0, translation: 2.0}
train:
  epochs: 1
  batch_size: 8
  lr: 0.003
  log_every: 1
  progress: false
  out_dir: runs/vae/tiny
data:
  path: data/tiny.npz
  val: test
  val_max_samples: 64
