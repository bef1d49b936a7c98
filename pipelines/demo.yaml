# The demo recipe: a small model and a short schedule that learns on `moca3d synth` data on a CPU
# in a few minutes. Same sections as omni3d_paper.yaml.

# moca3d prepare: the paper's thresholds; synth leaves some tight boxes out (as ARKitScenes,
# nuScenes and Objectron do), which the demo completes from the projected corners.
prepare:
  qualities: [Good]
  ignore_names: [dontcare, ignore, void]
  max_depth_m: 1.0e+8
  max_depth_error: 0.5
  truncation_thres: 0.75
  visibility_thres: 0.25
  min_height_frac: 0.05
  max_height_frac: 1.5
  min_area_px: 1024
  area_image_size: 512
  box_fill: projected
  splits: [train, val, test]

# moca3d train: a short schedule for a CPU.
train:
  seed: 0
  epochs: 6
  epoch_length: 1024
  warmup_epochs: 1
  batch_size: 16
  effective_batch_size: 32
  lr: 1.0e-3
  weight_decay: 0.02
  lr_multipliers: {transformer_decoder: 1.5, box_embedding: 2.0}
  no_decay: [position_encoding, box_embedding]
  clip_grad_norm: 20.0
  ema_decay: 0.99
  amp: auto
  device: auto
  num_workers: 0
  datasets: []
  train_split: train
  val_split: val
  val_samples: 256
  val_batch_size: 64

aug:
  enabled: true
  flip_prob: 0.4
  rotation_deg: 10.0
  feature_noise_sigma: 0.01
  box_jitter_sigma: 0.02
  noise_start_epoch: 3

# A small network for the tiny demo backbone (64-channel 32×32 features); everything else as the paper.
model:
  feature_channels: 64
  d_model: 128
  nhead: 4
  encoder_layers: 2
  decoder_layers: 2
  dim_feedforward: 256
  dropout: 0.1
  heatmap_size: 128

# The paper's losses over the demo's short schedule (the warm-up is 5% of its epochs).
loss:
  schedule: reference

# moca3d eval: the demo's test split on a CPU.
eval:
  split: test
  datasets: []
  batch_size: 64
  device: auto
  num_workers: 0
  rectify: reference
  baseline_height_m: 1.0
