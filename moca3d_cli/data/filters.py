"""Which annotations become samples: the reference's rule set (docs/prepare.md), vectorised.

Every dropped annotation gets exactly one reason, the first rule it fails in `REASONS` order
(the reference's order, with our structural drops first). Thresholds come from the recipe's
`prepare:` section; nothing here has a default.
"""

from __future__ import annotations

import numpy as np

from ..config.data import QUALITIES, FilterConfig
from ..geometry.letterbox import PAPER_FRAME_PX

REASONS = (
    "missing_image",       # image_id not in the file's images
    # A value that cannot be judged (wrong type, not finite) drops its annotation, not the file:
    "bad_image_size",      # the image's width/height not a positive integer
    "bad_file_path",       # the image's file_path not a non-empty string
    "image_outside_root",  # the image's file_path leaves --images-root (../, absolute, a symlink out)
    "image_not_found",     # the image's file_path names no regular file under --images-root
    "bad_intrinsics",      # the image's K not finite, or fx/fy <= 0 (no projection, no virtual depth)
    "bad_bbox3D_cam",      # a corner coordinate null or not finite
    "bad_center_cam",      # not 3 finite numbers
    "bad_dimensions",
    "bad_category_name",   # not a string
    "bad_valid3D",         # not true/false/0/1 (-1 and null = not available)
    "bad_behind_camera",
    "bad_lidar_pts",       # not a finite number (null = -1 = not available)
    "bad_segmentation_pts",
    "bad_depth_error",
    "bad_truncation",
    "bad_visibility",
    "bad_tight_box",       # bbox2D_tight not 4 finite numbers (absent, null, [] or negative = no box)
    "corner_z_le_0",       # a bbox3D_cam corner at or behind the camera plane cannot be projected
    "ignore_name",
    "quality_good",        # a quality group the recipe does not keep: 8 corners inside,
    "quality_moderate",    # 4-7 inside,
    "quality_poor",        # 0-3 inside
    "no_tight_box",        # bbox2D_tight missing and --box-fill none
    "box_fill_failed",     # missing, and the projected/SAM2 completion gave no box
    "box_outside_image",   # the tight box reaches beyond the image by more than BOX_TOLERANCE_FRAC of its side
    "behind_camera",
    "invalid_3d",          # valid3D false
    "dimensions",          # a dimension <= 0
    "max_depth",           # center_cam z beyond max_depth_m
    "lidar_pts",           # == 0 (-1 = not available passes)
    "segmentation_pts",    # == 0
    "depth_error",
    "truncation",
    "visibility",
    "box_height",          # tight-box height outside (min_height_frac, max_height_frac) of H
    "min_area",            # tight-box area after resizing the longest side to the letterbox side
)
REASON_INDEX = {name: i for i, name in enumerate(REASONS)}
KEPT = -1
# Annotated boxes a little past the border (rounding, inclusive pixel ends) are clipped to the image;
# beyond this fraction of the image side the box does not describe this image.
BOX_TOLERANCE_FRAC = 0.02


def quality_index(uv_px: np.ndarray, width: np.ndarray, height: np.ndarray) -> np.ndarray:
    """(N, 8, 2) projected corners -> (N,) index into QUALITIES: 8 inside Good, 4-7 Moderate, 0-3 Poor.

    Inside means 0 <= u < W and 0 <= v < H on the unrounded floats, in original pixels.
    """
    u, v = uv_px[..., 0], uv_px[..., 1]
    inside = (u >= 0) & (u < width[:, None]) & (v >= 0) & (v < height[:, None])
    n = inside.sum(axis=1)
    return np.where(n == 8, 0, np.where(n >= 4, 1, 2)).astype(np.int8)


def assign(reason: np.ndarray, name: str, mask: np.ndarray) -> None:
    """Give `name` to the still-kept rows where `mask` holds (earlier reasons win)."""
    reason[(reason == KEPT) & mask] = REASON_INDEX[name]


def bad_intrinsics(K: np.ndarray) -> np.ndarray:
    """(N, 3, 3) -> (N,) rows whose K cannot project: not finite, or a focal length <= 0."""
    finite = np.isfinite(K).all(axis=(1, 2))
    with np.errstate(invalid="ignore"):
        return ~finite | ~(K[:, 0, 0] > 0) | ~(K[:, 1, 1] > 0)


def apply_pre_box_rules(cfg: FilterConfig, reason, masks: dict, category_name, quality) -> None:
    """The rules that come before the tight box is needed (box completion runs only on survivors).

    `masks`: reason -> (N,) bool for the data-driven rules (missing_image, the bad_* value faults,
    corner_z_le_0), applied in REASONS order.
    """
    for name in REASONS[:REASON_INDEX["ignore_name"]]:
        if name in masks:
            assign(reason, name, masks[name])
    assign(reason, "ignore_name", np.isin(category_name, np.asarray(cfg.ignore_names, dtype=str)))
    for i, name in enumerate(QUALITIES):
        if name not in cfg.qualities:
            assign(reason, f"quality_{name.lower()}", quality == i)


def clip_to_image(reason, box_px: np.ndarray, width: np.ndarray, height: np.ndarray) -> np.ndarray:
    """Drop (box_outside_image) boxes reaching past the image by more than BOX_TOLERANCE_FRAC of its side;
    return the boxes clipped to [0, W] x [0, H]."""
    W, H = width.astype(np.float64), height.astype(np.float64)
    side = np.stack([W, H, W, H], axis=1)
    outside = (box_px < -BOX_TOLERANCE_FRAC * side) | (box_px > (1 + BOX_TOLERANCE_FRAC) * side)
    assign(reason, "box_outside_image", outside.any(axis=1))
    return np.clip(box_px, 0.0, side)


def apply_post_box_rules(cfg: FilterConfig, reason, ann, box_px, width, height) -> None:
    """The reference's remaining rules, on the (possibly completed) tight box and the image size. The area rule
    measures in the paper's 512 letterbox whatever the model's input_size, so a model run at 256 trains and is
    scored on the same annotations as one at 512."""
    assign(reason, "behind_camera", ann.behind_camera)
    assign(reason, "invalid_3d", ~ann.valid3D)
    assign(reason, "dimensions", (ann.dimensions <= 0).any(axis=1))
    assign(reason, "max_depth", ann.center_cam[:, 2] > cfg.max_depth_m)
    assign(reason, "lidar_pts", ann.lidar_pts == 0)
    assign(reason, "segmentation_pts", ann.segmentation_pts == 0)
    assign(reason, "depth_error", ann.depth_error > cfg.max_depth_error)
    assign(reason, "truncation", ann.truncation >= cfg.truncation_thres)
    assign(reason, "visibility", (ann.visibility >= 0) & (ann.visibility <= cfg.visibility_thres))
    h = box_px[:, 3] - box_px[:, 1]
    H = height.astype(np.float64)
    assign(reason, "box_height", (h <= cfg.min_height_frac * H) | (h >= cfg.max_height_frac * H))
    # The reference scales the box corners first, then measures: keep that order for exact ties.
    scale = PAPER_FRAME_PX / np.maximum(width, height).astype(np.float64)
    scaled = box_px * scale[:, None]
    area = (scaled[:, 2] - scaled[:, 0]) * (scaled[:, 3] - scaled[:, 1])
    assign(reason, "min_area", ~(area >= cfg.min_area_px))
