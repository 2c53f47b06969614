# PSMNet, the shipped default model: small CPU-friendly network (128 x 256 panoramas,
# 128 x 128 top-down view, 160 deg), trained on the project's own synthetic scenes only.
# Paths are relative to the folder psmnet-train runs in. Pre-render the training pairs first:
#   python -m psmnet_core.datasets.cache --out runs/cache_128_v2 --pairs 6000 --height 128 --workers 2
#   python -m psmnet_core.datasets.cache --out runs/val_128_v2 --pairs 64 --seed 1000000 --height 128
# (or use  train: {kind: synthetic}  to render every sample on the fly, seeds >= 10_000_000)
model:
  equi_height: 128
  topdown_size: 128
  topdown_fov_deg: 160.0
  single_view: false
data:
  train: {kind: cache, path: runs/cache_128_v2}
  val: {kind: cache, path: runs/val_128_v2}
augment:                       # the paper's pose noise and anchor swap, plus consistent image augmentations
  pose_noise: true
  noise_translation_m: 1.0
  noise_rotation_deg: 40.0
  noise_probability: 0.9       # a tenth of the samples keep the true pose (the paper trains both settings)
  swap_probability: 0.5
  mirror_probability: 0.5
  roll_anchor: true
  roll_secondary: true
  photometric: true
train:
  out_dir: runs/psmnet_default
  steps: 8000                  # about 1 s a step on 2 CPU cores; stop any time, --resume continues
  batch_size: 6                # the paper: Adam, lr 1e-4, batch 6
  lr: 1.0e-4
  lr_schedule: cosine          # constant 1e-4 to step 4000, then cosine down to lr_min at the last step
  lr_decay_start: 4000
  lr_min: 1.0e-6
  amp: true                    # CUDA only
  seed: 0
  threads: 2
  workers: 0
  log_every: 10
  val_every: 200
  val_pairs: 64
  checkpoint_every: 200
  keep_checkpoints: 30
