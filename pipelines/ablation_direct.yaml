# Ablation: direct regression instead of heatmaps: RoI-Align of the fused feature on the box and an
# MLP to 8 corners and 8 virtual depths (model.direct_* sizes, loss.direct_* weights).
base: omni3d_paper

model:
  head: direct
