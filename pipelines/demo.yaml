# The demo recipe: a small model and a short schedule that learns on `moca3d synth` data on a CPU
# in a few minutes. It starts from the paper's recipe and lists only what it changes
# (`moca3d config demo` prints it resolved).
base: omni3d_paper

# moca3d prepare: the paper's thresholds; synth leaves some tight boxes out (as ARKitScenes,
# nuScenes and Objectron do), which the demo completes from the projected corners.
prepare:
  box_fill: projected
  sam2_checkpoint: null

# moca3d train: 2 epochs of 512 samples, which fine-tune the shipped demo model (demo.init=shipped) within the
# demo's 2 min on a 2-core EPYC (73-79 s whole demo beside a test suite; 4 epochs took 109-129 s quiet and changed
# PAG_uv by under 0.1 px), 4 min on a CPU 2x slower. Small batches without accumulation give more optimizer steps
# for the same CPU time. With demo.init=none the same schedule trains from scratch (far from converged).
train:
  seed: 0
  epochs: 2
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

# A small network for the tiny demo backbone, at the paper's ratios on a 256 letterbox: 16-px tokens
# (16×16 of the 64-channel backbone) and 64×64 heatmaps, 4-px cells, two upsampling stages as the paper
# (docs/demo.md's resolution study: the 16-px cells of a 512 letterbox with 32-px tokens cap PAG_uv).
# Three encoder and three decoder layers (on 256 tokens nearly free beside the convolutions) and no
# dropout (attention dropout doubles the step time on a CPU).
model:
  feature_channels: 64
  input_size: 256
  patch_size: 16
  d_model: 64
  nhead: 2
  encoder_layers: 3
  decoder_layers: 3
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

# moca3d demo: the parts of the demo that are not a stage's section (`demo.KEY=VALUE` overrides).
demo:
  images: 500                    # synthetic images over all sources and splits
  # pretrained: the shipped tiny ViT trained on our renders (the `pretrain:` section below; not DINOv3);
  # random: a random DINOv3-layout ViT of width model.feature_channels and backbone_depth/heads.
  backbone: pretrained
  backbone_depth: 2
  backbone_heads: 2
  # shipped: fine-tune the packaged demo model (`moca3d train-demo-model`); none: train from scratch.
  init: shipped
  finetune_lr: 5.0e-4

# moca3d pretrain-backbone: the demo's backbone, a tiny ViT in the DINOv3 original .pth layout trained
# on `moca3d synth` scenes of seed 1000 (the demo refuses seeds >= 1000, so it never sees them) to carry
# the dense geometry the renderer knows (geometry/surface_maps.py). Not DINOv3.
pretrain:
  seed: 1000
  images: 3000
  val_images: 100
  image_size: 256
  embed_dim: 64
  depth: 4
  num_heads: 2
  patch_size: 16
  num_register_tokens: 4
  readout_up: 4
  epochs: 8
  batch_size: 16
  lr: 1.0e-3
  weight_decay: 0.02
  warmup_steps: 50
