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

# moca3d train: a short schedule for a CPU (`moca3d demo`: ~4600 samples, 9 epochs: the PAG_uv margin over the box-corner baseline is thin at 6). Small batches without
# accumulation give more optimizer steps for the same CPU time, which is what a short run needs.
train:
  seed: 0
  epochs: 9
  epoch_length: 512
  warmup_epochs: 0.25
  batch_size: 8
  effective_batch_size: 8
  lr: 2.0e-3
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
  val_samples: 96
  val_batch_size: 64

aug:
  enabled: true
  flip_prob: 0.4
  rotation_deg: 10.0
  feature_noise_sigma: 0.01
  box_jitter_sigma: 0.02
  noise_start_epoch: 2

# A small network for the tiny demo backbone (64-channel 32×32 features); everything else as the paper.
# Sized for a 2-core CPU (`moca3d demo`): one encoder and one decoder layer, 64×64 heatmaps (the
# 128×128 convolutions cost 2.5× more) and no dropout (attention dropout doubles the step time).
model:
  feature_channels: 64
  d_model: 64
  nhead: 2
  encoder_layers: 1
  decoder_layers: 1
  dim_feedforward: 128
  dropout: 0.0
  heatmap_size: 64
  # The box-prior gate open from the start (sigmoid 0.95; the paper's −3 gives 0.047): where the
  # box is is what a short run must learn first.
  box_prior_init_logit: 3.0

# The paper's losses, with the corner (fine, soft-argmax L1) term weighted 20 instead of 2 and on
# from the first step together with depth (the reference switches both on after 5% of training, a
# whole epoch here). On the demo data, val PAG_uv after 2 epochs: 22 px with these, 40 px without.
loss:
  schedule: reference
  warmup_threshold: 0.0
  start_fine: 20.0
  end_fine: 20.0

# moca3d eval: the demo's test split on a CPU.
eval:
  split: test
  datasets: []
  batch_size: 64
  device: auto
  num_workers: 0
  rectify: reference
  baseline_height_m: 1.0
