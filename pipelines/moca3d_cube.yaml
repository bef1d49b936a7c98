# MoCA3D-Cube: the parametric 3D box adapter fine-tuned jointly with MoCA3D (the reference's
# MoCA_cube_config / train_cube.py recipe).
#
#   moca3d train --recipe moca3d_cube --prepared P --features F --init CKPT --out runs/train/cube
#   moca3d eval --checkpoint runs/train/cube/checkpoints/best.safetensors --features F --prepared P --out runs/eval/cube
#
# CKPT is a MoCA3D checkpoint (`moca3d train`'s, or the released moca3d.safetensors). The backbone
# stays frozen (features are cached); MoCA3D trains at 2% of the adapter's learning rate.

train:
  task: cube
  seed: 42
  epochs: 100
  epoch_length: 50000            # not in the reference's cube recipe; as MoCA3D's
  warmup_epochs: 5
  batch_size: 16
  effective_batch_size: 32       # the reference's batch 16 × accumulation 2
  lr: 1.0e-4                     # the adapter's
  weight_decay: 2.0e-3
  lr_multipliers: {"moca.": 0.02}  # MoCA3D at 1e-4 × 0.02 = 2e-6
  no_decay: []                   # besides 1-D tensors and biases
  clip_grad_norm: 5.0
  ema_decay: 0.999
  amp: auto
  device: auto
  num_workers: 2
  datasets: []
  train_split: train
  val_split: val
  val_samples: 5000
  val_batch_size: 64

# No rotation or flip: a turned or mirrored feature map has no camera-frame box to learn from.
aug:
  enabled: true
  flip_prob: 0.0
  rotation_deg: 0.0
  feature_noise_sigma: 0.01
  box_jitter_sigma: 0.02
  noise_start_epoch: 5

# The network's architecture comes from --init; these training-time settings from here. As the
# reference, MoCA3D fine-tunes in training mode (dropout, token masking, box-prior dropout on).
model:
  dropout: 0.15
  box_prior_dropout: 0.1
  token_mask_prob: 0.25
  mask_block_prob: 0.4
  block_mask_hw: 4
  exclude_masked_token_attn: true
  mask_scale_by_keep_ratio: false
  augment_per_sample: false

cube:
  roi_size: 7                    # RoI-Align of the decoder feature on the 2D box
  roi_sampling_ratio: 2
  roi_channels: 128
  hidden: 256
  dropout: 0.1
  roi_erase_prob: 0.3            # training only: one RoI rectangle zeroed ...
  roi_erase_min: 0.15            # ... its sides 15-45% of the RoI's
  roi_erase_max: 0.45
  max_log_residual: 6.0
  min_depth_m: 1.0e-6
  min_size_m: 1.0e-3
  min_uncertainty: 1.0e-3

cube_loss:
  uncertainty_scale: 1.414       # total = mean(√2·e^(−μ)·(L_center + L_size + L_rotation + L_chamfer) + μ)
  center_weight: 1.0
  size_weight: 1.0
  rotation_weight: 1.0
  chamfer_weight: 1.0

eval:
  split: test
  datasets: []
  batch_size: 64
  device: auto
  num_workers: 2
  rectify: reference
  baseline_height_m: 1.0
