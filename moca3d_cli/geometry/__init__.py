"""Pure geometry (no I/O): camera, letterbox, corner ordering, cuboid fitting, 3D box IoU, 2D box IoU."""

from .box2d import box2d_iou
from .camera import depth_to_virtual, project, unproject, virtual_scale, virtual_to_depth
from .corners import FLIP_INDEX, canonical_order
from .cuboid import cuboid_pose, infer_vertex_order, kabsch_cuboid, linear_assignment, pca_cuboid, rectify_cuboid
from .iou3d import box3d_iou, box3d_overlap, box3d_validity, box3d_vertex_order, box3d_volume, corner_angle_error_deg
from .letterbox import (
    Letterbox,
    from_letterbox_rows,
    letterbox,
    letterbox_arrays,
    letterbox_image,
    padding_masks,
    to_letterbox_rows,
)

__all__ = [
    "depth_to_virtual",
    "project",
    "unproject",
    "virtual_scale",
    "virtual_to_depth",
    "FLIP_INDEX",
    "canonical_order",
    "Letterbox",
    "letterbox",
    "letterbox_arrays",
    "letterbox_image",
    "padding_masks",
    "from_letterbox_rows",
    "to_letterbox_rows",
    "cuboid_pose",
    "infer_vertex_order",
    "kabsch_cuboid",
    "linear_assignment",
    "pca_cuboid",
    "rectify_cuboid",
    "box3d_iou",
    "box3d_overlap",
    "box3d_validity",
    "box3d_volume",
    "box3d_vertex_order",
    "corner_angle_error_deg",
    "box2d_iou",
]
