# The paper's recipe on Omni3D (MoCA3D, feature mode on frozen DINOv3 ViT-L/16 features).
# Each stage reads its own sections; override any key on the command line with section.key=value.

# moca3d prepare: MoCA3D's filtered_annotations rule set with Cube R-CNN's Base.yaml thresholds
# (spec/data_eval.md §b). Each dropped annotation is counted under the first rule it fails.
prepare:
  qualities: [Good]              # quality groups kept: Good = all 8 projected corners inside the image
  ignore_names: [dontcare, ignore, void]
  max_depth_m: 1.0e+8            # drop if center_cam z > this
  max_depth_error: 0.5           # drop if depth_error > this (-1 = not available passes)
  truncation_thres: 0.75         # drop if truncation >= this
  visibility_thres: 0.25         # drop if 0 <= visibility <= this
  min_height_frac: 0.05          # drop if tight-box height <= this * image height
  max_height_frac: 1.5           # drop if tight-box height >= this * image height
  min_area_px: 1024              # keep if the tight box covers >= this many px² ...
  area_image_size: 512           # ... after resizing the longest image side to this
  box_fill: none                 # missing bbox2D_tight: none (drop) | projected | sam2 (needs sam2_checkpoint)
  splits: [train, val, test]

# moca3d train: the paper's schedule (spec/model.md §6), with the LR schedule stepped per optimizer
# step (the reference's runs at half speed) and batch × accumulation × GPUs kept at 192.
train:
  seed: 42
  epochs: 120
  epoch_length: 50000            # annotations drawn per epoch, sources ∝ √(image count)
  warmup_epochs: 5
  batch_size: 32                 # per GPU and micro-batch
  effective_batch_size: 192      # accumulation = 192 / (32 × GPUs): 6 on one GPU, 2 on three
  lr: 2.0e-4
  weight_decay: 0.02
  lr_multipliers: {transformer_decoder: 1.5, box_embedding: 2.0}
  no_decay: [position_encoding, box_embedding]
  clip_grad_norm: 20.0
  ema_decay: 0.999
  amp: auto                      # bf16 on CUDA where supported, else fp16 + GradScaler; fp32 on CPU
  device: auto
  num_workers: 2
  datasets: []                   # all sources of the prepared artifact
  train_split: train
  val_split: val
  val_samples: 5000
  val_batch_size: 64

# Feature-space augmentation (train only): rotation and flip, then noise and jitter from epoch 5.
aug:
  enabled: true
  flip_prob: 0.4
  rotation_deg: 10.0
  feature_noise_sigma: 0.01
  box_jitter_sigma: 0.02
  noise_start_epoch: 5
