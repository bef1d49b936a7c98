# Ablation: the paper's recipe without the box prior map (the gated 2D-box channel added to the
# features); the box still enters through its embedding query.
base: omni3d_paper

model:
  use_box_prior: false
