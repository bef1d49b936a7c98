"""Trivial predictors that give the metrics a scale: what the 2D box alone, and the box with the category's
typical size, already tell. Both put the 8 corners on the 4 corners of the tight 2D box (the 4 lowest of the
canonical order at the box's bottom-left/right corners, the 4 highest at its top ones, two each) at one depth
Z = f_y · H / box height in pixels, an object H tall filling the box:

  box_corners     H = eval.baseline_height_m (1 m): the box and K, nothing else.
  category_size   H = the mean height of the annotation's category over the prepared train split (the size
                  prior a photo's visible category gives); categories unseen there use all train rows' mean.

Neither reads the GT 3D box or depths of the rows it predicts; their corners are coplanar, so IoU3D is 0.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .data.samples import Samples

Prediction = tuple[np.ndarray, np.ndarray]   # corners (M, 8, 2) in letterbox px, depths (M, 8) m


def _box_corners_at(samples: Samples, height_m: np.ndarray) -> Prediction:
    x1, y1, x2, y2 = (samples.box_norm.astype(np.float64) * samples.letterbox_px).T
    bottom = [(x1, y2), (x1, y2), (x2, y2), (x2, y2)]
    top = [(x1, y1), (x1, y1), (x2, y1), (x2, y1)]
    uv = np.stack([np.stack(p, axis=-1) for p in bottom + top], axis=1)
    box_h_px = np.maximum((y2 - y1) / samples.letterbox[:, 0].astype(np.float64), 1e-6)
    depth = samples.K[:, 1, 1].astype(np.float64) * height_m / box_h_px
    return uv, np.repeat(depth[:, None], 8, axis=1)


def box_corners(samples: Samples, train: Samples | None = None, height_m: float = 1.0) -> Prediction:
    return _box_corners_at(samples, np.full(len(samples), float(height_m)))


def object_height_m(samples: Samples) -> np.ndarray:
    """(M,) the GT box's height: Omni3D's vertices 0 and 3 differ along the object's y (up) axis only."""
    box = samples.bbox3d_cam.astype(np.float64)
    return np.linalg.norm(box[:, 3] - box[:, 0], axis=-1)


def category_heights_m(train: Samples) -> tuple[dict[str, float], float]:
    """Mean height per category over `train`, and over all its rows (for categories it lacks)."""
    heights = object_height_m(train)
    if not len(heights):
        return {}, 1.0
    means = {str(c): float(heights[train.category == c].mean()) for c in np.unique(train.category)}
    return means, float(heights.mean())


def category_size(samples: Samples, train: Samples | None, height_m: float = 1.0) -> Prediction:
    """`train` None or without categories (a file from before they were recorded): the box_corners rule."""
    if train is None or not (train.category != "").any():
        return box_corners(samples, None, height_m)
    means, overall = category_heights_m(train)
    return _box_corners_at(samples, np.array([means.get(str(c), overall) for c in samples.category]))


# name -> (samples, train samples, eval.baseline_height_m) -> prediction; the one list of baselines.
BASELINES: dict[str, Callable[[Samples, Samples | None, float], Prediction]] = {
    "box_corners": box_corners,
    "category_size": category_size,
}
