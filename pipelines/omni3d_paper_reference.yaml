# The paper's recipe with the reference implementation's training choices where ours differ by
# default (docs/differences.md lists what still differs, and why):
#  - fp16 autocast with a GradScaler, as the reference trains (ours picks bf16 where the GPU has it);
#  - at most 4 annotations of one image per epoch, the reference's feature-training `--max-cap 4`.
base: omni3d_paper

train:
  amp: fp16
  max_annotations_per_image: 4
