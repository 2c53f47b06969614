# The single-view model, the appearance lever's baseline (run A): 500 steps from the shipped
# single-view weights on runs/cache_128_v6 with the schedule and seed of psmnet_edges_off.yaml.
# single_view_appearance.yaml differs only in the appearance probabilities. Not shipped.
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
train:
  out_dir: runs/single_view_appearance_off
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
