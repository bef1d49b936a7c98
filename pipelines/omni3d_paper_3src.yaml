# The reference's three-source evaluation: the paper's recipe on KITTI, SUNRGBD and Hypersim, the
# sources whose Omni3D annotations carry bbox2D_tight, so no SAM2 completion is needed.
base: omni3d_paper

prepare:
  box_fill: none                 # the three sources have every tight box
  sam2_checkpoint: null

train:
  datasets: [KITTI, SUNRGBD, Hypersim]

eval:
  datasets: [KITTI, SUNRGBD, Hypersim]
