"""The scoring sections: `eval:` and `compare:`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class EvalConfig:
    """The `eval:` recipe section (values in `pipelines/omni3d_paper.yaml`)."""

    split: str
    datasets: list[str]            # sources to score; empty = all in the split
    batch_size: int
    device: str
    num_workers: int
    # reference: the published rectification, bug included (the PCA order inference mirrors the
    # yaw, see geometry/cuboid.py); corrected: it uses the principal axes themselves.
    rectify: Literal["reference", "corrected"]
    baseline_height_m: float
    # Omni3D-format predictions: detections in descending score each take the unmatched GT of highest
    # 2D IoU ≥ match_iou (as Omni3D's evaluator), of any category unless match_category; below
    # min_score they are left out (of the matching and of AP).
    match_iou: float
    match_category: bool
    min_score: float
    # how an Omni3D-format `bbox` is written: Cube R-CNN's x, y, w, h, or x1, y1, x2, y2 (other writers)
    omni3d_bbox: Literal["xyxy", "xywh"]
    # Cube R-CNN's category_meta.json naming the contiguous category ids; None: one found beside the file
    omni3d_categories: str | None
    # `--ap`: the GT scored — omni3d: the raw Omni3D files of the split that prepare read (Omni3D's test
    # set, what Cube R-CNN's evaluator scores), prepared: only the annotations prepare kept — Omni3D's
    # GT ignore rules (its test filter settings) and the sources it scores by proximity
    ap_ground_truth: Literal["omni3d", "prepared"]
    ap_truncation_max: float
    ap_visibility_min: float
    ap_min_height_frac: float
    ap_max_height_frac: float
    ap_max_depth_m: float
    ap_proximity_sources: list[str]
    # a predicted box whose corner angles are further than this from 90° is no cuboid (IoU3D 0)
    cuboid_tol_deg: float


@dataclass
class CompareConfig:
    """The `compare:` recipe section."""

    nhd: Literal["mean", "sum"]     # Table 2's NHD: the mean over the 8 corners, or the paper's sum (8x)
