# PSMNet, third and last phase of the shipped default model: 2400 steps from the end of
# psmnet_default.yaml (runs/psmnet_default/last.pt, step 8000) with the layout branch trained
# through the true pose nudged by the inference-time pose error (train.layout_pose: ground_truth,
# docs/training.md). Same data and augmentations; a fresh Adam; lr 1e-4 to step 800, then
# cosine to 1e-6. Export runs/psmnet_finetune/last.pt as psmnet_core/weights/psmnet_default.pt.
model:
  equi_height: 128
  topdown_size: 128
  topdown_fov_deg: 160.0
  single_view: false
data:
  train: {kind: cache, path: runs/cache_128_v2}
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
  out_dir: runs/psmnet_finetune
  init_from: runs/psmnet_default/last.pt
  layout_pose: ground_truth
  steps: 2400
  batch_size: 6
  lr: 1.0e-4
  lr_schedule: cosine
  lr_decay_start: 800
  lr_min: 1.0e-6
  amp: true
  seed: 1
  threads: 2
  workers: 0
  log_every: 10
  val_every: 400
  val_pairs: 64
  checkpoint_every: 200
  keep_checkpoints: 30
