# The single-view model, the exposure lever (run B of the pair with single_view_appearance_off.yaml; docs/results.md,
# "Tone mapping of the inputs"). Identical to its baseline but for augment.exposure_stops. Not shipped.
model:
  equi_height: 128
  topdown_size: 128
  topdown_fov_deg: 160.0
  single_view: true
  edge_channels: false
data:
  train: {kind: cache, path: runs/cache_128_v6}
  val: {kind: cache, path: runs/val_128_v6}
augment:
  pose_noise: true
  noise_translation_m: 1.0
  noise_rotation_deg: 40.0
  noise_probability: 0.9
  swap_probability: 0.5
  mirror_probability: 0.5
  roll_anchor: true
  roll_secondary: true
  photometric: true
  exposure_stops: [-1.5, 0.0]
train:
  out_dir: runs/single_view_exposure
  init_from: psmnet_core/weights/single_view_default.pt
  steps: 500
  batch_size: 6
  lr: 5.0e-5
  lr_schedule: cosine
  lr_decay_start: 300
  lr_min: 1.0e-6
  amp: true
  seed: 5
  threads: 1
  workers: 0
  log_every: 10
  val_every: 500
  val_pairs: 64
  checkpoint_every: 100
  keep_checkpoints: 3
