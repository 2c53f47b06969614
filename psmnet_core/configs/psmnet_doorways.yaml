# PSMNet, a further fine-tune on rooms with open doorways that show the space behind them
# (psmnet_core.synth, doorway_share 0.6, opening_prob 0; docs/synth.md "Beyond the layout").
# Not shipped; docs/results.md ("What limits these numbers", fifth round) gives its state.
# Data: python -m psmnet_core.datasets.cache --out runs/cache_128_v5 --pairs 10000
#   --seed 10020000 --height 128 --workers 2
# 2400 steps from the shipped weights, a fresh Adam, lr 5e-5 to step 800, then cosine to 1e-6.
model:
  equi_height: 128
  topdown_size: 128
  topdown_fov_deg: 160.0
  single_view: false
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
  out_dir: runs/psmnet_doorways
  init_from: psmnet_core/weights/psmnet_default.pt
  layout_pose: ground_truth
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
