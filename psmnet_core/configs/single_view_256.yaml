# The single-view model at twice the shipped input size: 256 x 512 panoramas and a 256 x 256 top-down view
# (docs/results.md, "Resolution"; not shipped). Warm-started from the shipped weights: the network is
# convolutional and keeps every weight (it has no size-dependent layer).
# The schedule of the shipped model's last phase (*_finetune.yaml): 2400 steps, a fresh Adam, lr 1e-4 to
# step 800, then cosine to 1e-6; the pair with psmnet_256.yaml has the same seed and data order.
# Data (the current generator, the seeds of runs/cache_128_v6 rendered at 256 rows; validation at 512 rows,
# read at 256):
#   python -m psmnet_core.datasets.cache --out runs/cache_256_v6 --pairs 2400 --height 256 --workers 2
#   python -m psmnet_core.datasets.cache --out runs/val_512 --pairs 64 --seed 1000000 --height 512 --workers 2
model:
  equi_height: 256
  topdown_size: 256
  topdown_fov_deg: 160.0
  single_view: true
  edge_channels: false
data:
  train: {kind: cache, path: runs/cache_256_v6}
  val: {kind: cache, path: runs/val_512}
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
  out_dir: runs/single_view_256
  init_from: psmnet_core/weights/single_view_default.pt
  steps: 2400
  batch_size: 6
  lr: 1.0e-4
  lr_schedule: cosine
  lr_decay_start: 800
  lr_min: 1.0e-6
  amp: true
  seed: 1
  threads: 1
  workers: 0
  log_every: 10
  val_every: 200
  val_pairs: 64
  checkpoint_every: 50
  keep_checkpoints: 60
