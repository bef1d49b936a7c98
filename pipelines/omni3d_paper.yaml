# The paper's recipe on Omni3D (MoCA3D, feature mode on frozen DINOv3 ViT-L/16 features).
# Each stage reads its own sections; override any key on the command line with section.key=value.
# This file is the one home of every value of the recipe: the code has no defaults for what it sets,
# and the other recipes start from it (`base: omni3d_paper`) and list only what they change.
# `moca3d config omni3d_paper` prints it resolved.

# moca3d prepare: MoCA3D's filtered_annotations rule set with Cube R-CNN's Base.yaml thresholds
# (docs/prepare.md). Each dropped annotation is counted under the first rule it fails.
prepare:
  qualities: [Good]              # quality groups kept: Good = all 8 projected corners inside the image
  ignore_names: [dontcare, ignore, void]
  max_depth_m: 1.0e+8            # drop if center_cam z > this
  max_depth_error: 0.5           # drop if depth_error > this (-1 = not available passes)
  truncation_thres: 0.75         # drop if truncation >= this
  visibility_thres: 0.25         # drop if 0 <= visibility <= this
  min_height_frac: 0.05          # drop if tight-box height <= this * image height
  max_height_frac: 1.5           # drop if tight-box height >= this * image height
  min_area_px: 1024              # keep if the tight box covers >= this many px² in the 512 letterbox (any input_size)
  # The paper's data: ARKitScenes, nuScenes and Objectron have no bbox2D_tight; SAM2 completes them
  # from the projected box (docs/boxfill.md). none (drop them) | projected | sam2.
  box_fill: sam2
  # A SAM2 checkpoint you supply (not downloaded): a path relative to where you run, or pass --sam2 PATH.
  sam2_checkpoint: sam2.1_hiera_large.pt
  device: null                   # SAM2's device; null: CUDA if available
  splits: [train, val, test]
  # false: symlinks inside --images-root are followed wherever they point (Omni3D's datasets/ set-up links each
  # source in); true: refuse a file_path whose symlinks lead out of the root (a root others can write to)
  confine_symlinks: false

# moca3d train: the paper's schedule (docs/train.md), with the LR schedule stepped per optimizer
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
  max_annotations_per_image: null  # per epoch at most N annotations of an image drawn (reference: 4); null: no cap
  train_split: train
  val_split: val
  val_samples: 5000
  val_batch_size: 64
  task: moca3d                   # moca3d | cube (MoCA3D-Cube, see moca3d_cube.yaml)

# Feature-space augmentation (train only): rotation and flip, then noise and jitter from epoch 5.
aug:
  enabled: true
  flip_prob: 0.4
  rotation_deg: 10.0
  feature_noise_sigma: 0.01
  box_jitter_sigma: 0.02
  noise_start_epoch: 5
  clamp_corners: true            # reference: rotated corner labels clamped to [0, 1]; false keeps them unclamped

# The network (docs/train.md): the released model's sizes and in-model augmentation.
# Keys with "reference" comments keep the reference's behaviour so its checkpoint reproduces.
model:
  head: heatmap                  # heatmap (MoCA3D) | direct (regression ablation)
  feature_channels: 1024         # DINOv3 ViT-L/16
  d_model: 384
  nhead: 6
  encoder_layers: 4
  decoder_layers: 4
  dim_feedforward: 1024
  dropout: 0.15
  activation: relu
  # The letterbox side, pixels: the network's input, the frame prepare's targets and area rule are in and
  # the size cache-features letterboxes the images to (each stage checks that the one before agrees).
  input_size: 512
  patch_size: 16                 # input_size / patch_size = the 32×32 feature grid
  heatmap_size: 128
  # sine position encodings (reference: image PE un-normalised [y, x]; box PE ×2π [x, y])
  pe_temperature: 10000.0
  box_pe_temperature: 10000.0
  use_box_prior: true            # false: the no-box-prior ablation (ablation_no_box_prior.yaml)
  box_prior_init_logit: -3.0     # gate sigmoid ≈ 0.047 at init
  box_prior_clamp: 4.0
  box_prior_dropout: 0.1
  token_mask_prob: 0.25
  mask_block_prob: 0.4
  block_mask_hw: 4
  exclude_masked_token_attn: true
  mask_scale_by_keep_ratio: false
  augment_per_sample: false      # reference: prior dropout and mask mode drawn once per batch
  heatmap_bias_init: -2.19
  soft_argmax_beta: 100.0
  soft_argmax_mask_padding: false  # reference: padded cells keep softmax weight exp(0)
  # head: direct (ablation_direct.yaml): RoI-Align + MLP regression on the fused feature
  direct_roi_size: 7
  direct_compress_channels: 64
  direct_hidden: 512
  direct_max_depth: 100.0        # virtual depth that a normalised output of 1 means

# Losses (docs/train.md). schedule: reference (what the released weights used: fine steps to
# 2 and depth to 1 after the 5% warm-up, depth ramps to 5) | paper (fine 0→2, depth 0→5).
loss:
  schedule: reference
  start_coarse: 50.0
  end_coarse: 1.0
  start_fine: 2.0
  end_fine: 2.0
  start_depth: 1.0
  end_depth: 5.0
  warmup_threshold: 0.05
  peak: 50.0
  threshold: 0.05
  sigma_scale: 0.2
  min_denom: 2.0
  max_depth: 100.0               # virtual-depth targets clamped to [1e-4, this]
  coarse_beta: 0.1               # SmoothL1 β of the heatmap term ...
  fine_beta: 0.01                # ... of the soft-argmax corners ...
  depth_beta: 1.0                # ... and of the depth maps
  # head: direct
  direct_weight_fine: 2.0
  direct_weight_depth: 5.0
  direct_beta: 0.01

# moca3d eval (docs/eval.md): the reference's protocol on the test split. rectify:
# reference (its IoU3D rectification, mirrored-yaw order inference included) | corrected.
eval:
  split: test
  datasets: []                   # empty = every source in the split
  batch_size: 64
  device: auto
  num_workers: 2
  rectify: reference
  baseline_height_m: 1.0         # box_corners baseline: depth of an object this tall filling its 2D box
  # Omni3D-format predictions: by descending score, each detection takes the unmatched GT of highest 2D IoU >= this
  match_iou: 0.5
  match_category: false          # true: the matched detection must have the GT's category
  min_score: 0.0                 # Omni3D-format detections scoring below this are left out (matching and --ap)
  omni3d_bbox: xywh              # how the file writes `bbox`: xywh (Cube R-CNN's instances_to_coco_json) or xyxy
  omni3d_categories: null        # Cube R-CNN's category_meta.json for contiguous ids; null: the one beside the file
  # --ap scores against: omni3d (the split's raw Omni3D files that prepare read: Omni3D's test set, the number
  # Cube R-CNN's evaluator prints) | prepared (only the annotations prepare kept)
  ap_ground_truth: omni3d
  # --ap: Omni3D's test-time ignore rules (Base.yaml's TEST thresholds, is_ignore's fixed 1.5) and its proximity sources
  ap_truncation_max: 0.33333333  # GT with truncation >= this is ignored
  ap_visibility_min: 0.33333333  # GT with 0 <= visibility <= this is ignored
  ap_min_height_frac: 0.0625     # GT whose 2D box height <= this x image height is ignored (Cube R-CNN's do_test)
  ap_max_height_frac: 1.5        # ... or >= this x image height
  ap_max_depth_m: 1.0e+8         # GT centre farther than this is ignored
  ap_proximity_sources: [Objectron, SUNRGBD]   # not exhaustively annotated: only detections near a GT count
  cuboid_tol_deg: 1.0            # a predicted box whose corner angles stray further from 90° is no cuboid (IoU3D 0)

# moca3d compare: Table 2's NHD, mean over the 8 corners (the reference's number) | sum (the paper's form, 8x)
compare:
  nhd: mean

# moca3d cache-features: frozen DINOv3 ViT-L/16, last block after the final LayerNorm, patch tokens,
# letterbox of the prepared artifact (model.input_size) -> (1024, 32, 32) float16 per image (2 MiB); the
# reference computes fp32 and stores bf16.
features:
  backbone_family: dinov3        # model/backbone_families.py: the checkpoints --backbone may be, the layer read,
                                 # the image normalisation (mean/std); recorded in the store
  batch_size: null               # null: 1 on CPU (no batching gain on few cores), 16 on CUDA
  num_workers: 2                 # decoding/letterboxing processes, overlapped with the forward pass
  dtype: auto                    # autocast: bf16 on CUDA (fp16 without bf16) and on CPUs with native bf16, else fp32
  compression: none              # none | lzf | gzip; fp16 features barely compress, and only none is kill-safe
  skip_bad_images: false         # true: unreadable images are skipped (counted in the manifest), not an error
  device: null                   # null: CUDA if available (torchrun: cuda:LOCAL_RANK)

# moca3d predict: output options (the network's settings come from the checkpoint).
predict:
  device: null                   # null: CUDA if available
  dtype: auto                    # backbone compute dtype, as cache-features: auto | fp32 | bf16 | fp16
  heatmaps: false                # also write heatmaps.png
  control: false                 # also write control/ (edge and depth maps for generation pipelines)
  control_thickness_px: 2
  batch_size: 8                  # images per backbone pass
  decode_workers: 2              # many images: threads decoding the next pictures while the network runs
  overlays: false                # many images: overlays/<image>.png (a video: overlay.mp4)
  free_corners: false            # overlays: also the network's 8 free corners (the rectified cuboid is always drawn)
  min_score: 0.0                 # detections: keep score >= min_score
  categories: []                 # detections: keep these category_id (empty: all)
  ignore_exif: false             # read pictures in stored orientation (boxes then refer to stored pixels)
  max_side_px: 4096              # longer pictures are decoded at 1/2, 1/4 or 1/8 (boxes stay in full pixels)
  max_pixels: 100000000          # a header declaring more: a JPEG is decoded at 1/2..1/8, anything else refused
  max_file_mb: 512               # a larger picture file is refused before it is read
  head_memory_mb: 1024           # the head's working memory: boxes go through it in chunks that fit (docs/predict.md)
  # detections of one picture beyond this: the highest-scoring are kept, with a line (typed boxes: an error)
  max_boxes_per_image: 1000
  # warn below this box area in the 512 frame; null: prepare.min_area_px (the smallest box training saw)
  min_box_area_px: null

# moca3d serve: a local HTTP service (docs/serve.md); its limits bound what one request may cost.
serve:
  host: 127.0.0.1                # another address needs --token or --no-auth
  port: 8000
  workers: 1                     # processes, one model copy each (uvicorn's supervisor)
  device: null                   # null: CUDA if available
  dtype: auto                    # backbone compute dtype, as cache-features: auto | fp32 | bf16 | fp16
  threads: null                  # torch threads; null: the free cores shared among workers x model_threads
  model_threads: 1               # threads per worker running batches side by side on its one model copy
  max_request_bytes: 20000000    # the whole request body, checked while it arrives (413 beyond)
  max_image_pixels: 40000000     # width x height from the image header, before any decoding (413 beyond)
  # decoded pixels all requests of a worker hold at once (an RGB pixel is 3 bytes, and decoding, letterbox and
  # overlay take about 5 bytes more per pixel): a request past it waits, then 503 before decoding anything
  max_decoded_pixels: 160000000
  head_timeout_s: 10.0           # a connection's request head (its headers) must be in within this; closed otherwise
  keep_alive_s: 5                # an idle keep-alive connection is closed after this
  max_boxes: 100                 # boxes (or detections) per request
  request_timeout_s: 30.0        # queue wait + network pass; 504 beyond
  max_queue: 64                  # requests waiting or running per worker; 503 with Retry-After beyond
  retry_after_s: 1               # the Retry-After a 503 answers with
  batch_wait_ms: 5.0             # gather concurrent requests this long into one backbone/head batch
  max_batch_images: 16           # images per batch (one backbone pass)
  max_batch_boxes: 64            # boxes per head pass (its memory grows with them; a bigger request runs alone)
  min_score: 0.0                 # JSON detections: keep score >= min_score

# MoCA3D-Cube (train.task: cube, moca3d_cube.yaml): the reference's MoCA_cube_config adapter and loss.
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
