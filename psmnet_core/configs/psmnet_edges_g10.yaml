# PSMNet, the edge-channel comparison, lever on with the edge channels' input (and so their weights' pace) x 10.
# psmnet_edges_off.yaml and psmnet_edges.yaml differ only in model.edge_channels: the same shipped
# weights to start from (the edge channels' first-conv weights zero-initialised), the same data, seed,
# data order and schedule. Measured in docs/results.md ("Levers for real rooms"); not shipped.
# Data (the current generator: open doorways with the space behind, no wide openings):
#   python -m psmnet_core.datasets.cache --out runs/cache_128_v6 --pairs 2400 --height 128 --workers 2
#   python -m psmnet_core.datasets.cache --out runs/val_128_v6 --pairs 64 --seed 1000000 --height 128
# 500 steps, a fresh Adam, lr 5e-5 to step 300, then cosine to 1e-6 (as psmnet_doorways.yaml, shorter).
model:
  equi_height: 128
  topdown_size: 128
  topdown_fov_deg: 160.0
  single_view: false
  edge_channels: true
  edge_gain: 10.0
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
  out_dir: runs/psmnet_edges_g10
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
