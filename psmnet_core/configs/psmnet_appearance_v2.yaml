# PSMNet, appearance randomisation: the appearance pair again on the shipped models' own training data (the generator of
# runs/cache_128_v2, before the open doorways showed the space behind them), to tell what the 500 steps
# on runs/cache_128_v6 cost from what the lever gives. Otherwise as psmnet_appearance.yaml. Not shipped.
# Data (the first 2,400 pairs of the shipped models' second-phase cache, rendered at that commit):
#   git worktree add /tmp/wt_v2 70d65ea && cd /tmp/wt_v2 && PYTHONPATH=. python -m psmnet_core.datasets.cache \
#       --out RUNS/cache_128_v2 --pairs 2400 --height 128 --workers 2
model:
  equi_height: 128
  topdown_size: 128
  topdown_fov_deg: 160.0
  single_view: false
  edge_channels: false
data:
  train: {kind: cache, path: runs/cache_128_v2}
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
  sun_patch_probability: 0.3
  highlight_probability: 0.3
  camera_tone_probability: 0.8
  seam_probability: 0.3
  sensor_probability: 0.5
train:
  out_dir: runs/psmnet_appearance_v2
  init_from: psmnet_core/weights/psmnet_default.pt
  layout_pose: ground_truth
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
