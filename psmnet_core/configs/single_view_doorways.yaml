# The single-view baseline on the same doorway rooms as psmnet_doorways.yaml, as many steps,
# so that the two stay comparable. Not shipped (docs/results.md, fifth round).
model:
  equi_height: 128
  topdown_size: 128
  topdown_fov_deg: 160.0
  single_view: true
data:
  train: {kind: cache, path: runs/cache_128_v5}
  val: {kind: cache, path: runs/val_128_v2}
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
train:
  out_dir: runs/single_view_doorways
  init_from: psmnet_core/weights/single_view_default.pt
  steps: 2400
  batch_size: 6
  lr: 5.0e-5
  lr_schedule: cosine
  lr_decay_start: 800
  lr_min: 1.0e-6
  amp: true
  seed: 4
  threads: 2
  workers: 0
  log_every: 10
  val_every: 800
  val_pairs: 64
  checkpoint_every: 200
  keep_checkpoints: 30
