"""What every source `moca3d eval` scores becomes: a checkpoint's post-processed outputs
(stages/eval/from_checkpoint.py) or a predictions file's lines (stages/eval/from_files.py)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Predicted:
    """A source's predictions for the rows of the evaluated samples it covers."""

    rows: np.ndarray                      # (M,) indices into the evaluated samples
    uv_letterbox_px: np.ndarray           # (M, 8, 2) corners in the pixels of the prepared letterbox frame
    depth_m: np.ndarray                   # (M, 8)
    box_cam: np.ndarray | None = None     # (M, 8, 3) on the is_box rows (NaN elsewhere)
    is_box: np.ndarray | None = None      # (M,)
    cube_box_cam: np.ndarray | None = None  # MoCA3D-Cube's own box, scored as predictor `cube`
    matching: dict | None = None          # Omni3D format: how the detections matched
    detections: object | None = None      # Omni3D format: the valid detections (for --ap)
    gt_category: np.ndarray | None = None  # Omni3D format: every evaluated sample's GT category id
    category_names: dict | None = None    # Omni3D format: GT category names by id
    model_categories: list | None = None  # Omni3D format: the model's thing_classes (category_meta.json)
