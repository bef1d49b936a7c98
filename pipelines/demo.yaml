# The demo recipe: a small model and a short schedule that learns on `moca3d synth` data on a CPU
# in a few minutes. It starts from the paper's recipe and lists only what it changes
# (`moca3d config demo` prints it resolved).
base: omni3d_paper

# moca3d prepare: the paper's thresholds; synth leaves some tight boxes out (as ARKitScenes,
# nuScenes and Objectron do), which the demo completes from the projected corners.
prepare:
  box_fill: projected
  sam2_checkpoint: null

# moca3d train: a short schedule for a CPU (`moca3d demo`: ~4600 samples, 9 epochs: the PAG_uv margin over
# the box-corner baseline is thin at 6). Small batches without
# accumulation give more optimizer steps for the same CPU time, which is what a short run needs.
train:
  seed: 0
  epochs: 9
  epoch_length: 512
  warmup_epochs: 0.25
  batch_size: 8
  effective_batch_size: 8
  lr: 2.0e-3
  ema_decay: 0.99
  num_workers: 0
  val_samples: 96

aug:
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
  warmup_threshold: 0.0
  start_fine: 20.0
  end_fine: 20.0

# moca3d eval: the demo's test split on a CPU.
eval:
  num_workers: 0
