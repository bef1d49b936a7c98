# MoCA3D-Cube: the parametric 3D box adapter fine-tuned jointly with MoCA3D (the reference's
# MoCA_cube_config / train_cube.py recipe). The adapter's `cube:` and `cube_loss:` sections are the
# paper recipe's; this lists what the fine-tuning changes.
#
#   moca3d train --recipe moca3d_cube --prepared P --features F --init CKPT --out runs/train/cube
#   moca3d eval --checkpoint runs/train/cube/checkpoints/best.safetensors --features F --prepared P --out runs/eval/cube
#
# CKPT is a MoCA3D checkpoint (`moca3d train`'s, or the released moca3d.safetensors). The backbone
# stays frozen (features are cached); MoCA3D trains at 2% of the adapter's learning rate.
base: omni3d_paper

train:
  task: cube
  epochs: 100
  epoch_length: 50000            # MoCA_cube_config.yaml's 50,000
  batch_size: 16
  effective_batch_size: 32       # the reference's batch 16 × accumulation 2
  lr: 1.0e-4                     # the adapter's
  weight_decay: 2.0e-3
  lr_multipliers: {"moca.": 0.02}  # MoCA3D at 1e-4 × 0.02 = 2e-6
  no_decay: []                   # besides 1-D tensors and biases
  clip_grad_norm: 5.0

# Off, as the reference's train_cube.py builds its loader (no feature noise, no box jitter, no
# rotation or flip; a turned or mirrored feature map has no camera-frame box to learn from anyway).
aug:
  enabled: false
  flip_prob: 0.0
  rotation_deg: 0.0

# The network's architecture comes from --init; its training-time settings (dropout, token masking,
# box-prior dropout, on as in the reference, which fine-tunes MoCA3D in training mode) from the paper's model: section.
