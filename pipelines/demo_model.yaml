# The demo model: the demo recipe's network trained once, for hours, on synthetic scenes the demo never
# sees, and shipped in moca3d_cli/weights/ for `moca3d demo` to fine-tune (`moca3d train-demo-model`,
# docs/demo.md). It lists only what it changes from the demo recipe.
base: demo

# moca3d train-demo-model: the training scenes (seeds >= 1000; the demo refuses them).
demo_model:
  seed: 1001
  images: 6000

# Hours, not minutes: 80 epochs of 2048 samples (~164k), cosine from 2e-3 over all of them; larger batches
# than the demo's minutes (more samples per second on a CPU), EMA over a longer horizon.
train:
  seed: 1001
  epochs: 80
  epoch_length: 2048
  warmup_epochs: 1
  batch_size: 16
  effective_batch_size: 16
  lr: 2.0e-3
  ema_decay: 0.998
  val_samples: 512

aug:
  noise_start_epoch: 3
