"""MoCA3D's evaluation metrics, per instance and pooled (no I/O; numpy, float64).

Per instance (one annotation), with the reference's definitions (docs/metrics.md):

* PAG_uv — Hungarian matching of the 8 predicted to the 8 GT corners on 2D distance, then the
  mean matched distance. `pag_uv_px512` is in 512-letterbox pixels (the reference's number),
  `pag_uv_px` the same in original-image pixels (÷ letterbox scale), `pag_uv_naive_px512` the
  paper's index-wise form (prediction i against GT i, canonical order).
* PAG_d — the predicted depths follow the 2D matching; `pag_d_pct` = 100·mean |Δz| / z_gt and
  `depth_abs_m` = mean |Δz|, in metric depth (GT z clamped at 1 mm, as the reference's targets).
* NHD — the raw unprojected predicted corners (no box fitting) matched by Hungarian on 3D
  distance to GT `bbox3D_cam`; `nhd` = mean matched distance / GT space diagonal (the
  reference's form), `nhd_sum` = the sum form of the paper (8 × nhd).
* IoU3D — the predicted corners rectified to a cuboid (geometry.rectify_cuboid: PCA order
  inference + Kabsch with per-axis scale) against GT `bbox3D_cam`; 0 where either box is invalid,
  as the reference.

A predictor that outputs a box (MoCA3D-Cube, a `bbox3d_cam` line, an Omni3D `bbox3D`) passes it
as `pred_box_cam`: NHD then matches its corners and IoU3D takes the box itself, with no
rectification (rectifying a true cuboid of arbitrary pitch/roll would change it: exact GT boxes
scored 0.915 at ±30°), once it is checked to be a cuboid (planar faces, corner angles within
`cuboid_tol_deg` of 90°; else IoU3D 0 and the reason). PAG uses its projection.

Pooling is over instances (a dataset's instances; all instances for the total), as the reference:
the total is instance-weighted, not a mean of dataset means. A per-instance value that is not
finite or above ABSURD (a prediction at 1e300, a NaN model) is left out of that metric's mean and
counted in the block's `n_invalid[metric]`, never silently. IoU3D keeps the reference's rule: an
invalid box scores 0 and stays in the mean; `n_invalid["iou3d"]` counts those boxes.

A metric is one entry of METRIC_TABLE: how it is computed from the matched errors and pooled, its
name, and the views that show it (eval's table and plots, compare's tables, validation's columns,
the demo's table), which all read it from there.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .geometry.camera import project, unproject
from .geometry.cuboid import linear_assignment, pairwise_distances, rectify_cuboid
from .geometry.iou3d import box3d_overlap, box3d_validity, box3d_vertex_order
from .geometry.letterbox import PAPER_FRAME_PX

# The views a metric can be shown in (Metric.views); compare's tables are Metric.paper_table.
EVAL = "eval"              # eval's printed table, table.txt and the summary tables of report.html (and compare's)
PLOTS = "plots"            # eval's plots/: the error histograms and the per-dataset bars
WORST = "worst"            # report.html's galleries of the worst instances (ranked by it, captioned with it)
DEMO = "demo"              # the demo's final table
VAL = "val"                # validation: results.csv's val_<key>_<weights> columns
CUBE_VAL = "cube_val"      # validation of MoCA3D-Cube's box: val_cube_<key>_<weights>
NHD_THRESHOLDS = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0)


@dataclass(frozen=True)
class Matched:
    """N instances' errors after matching, from which every per-instance metric is computed."""

    uv_px512: np.ndarray        # (N, 8) 2D distance of each GT corner to its Hungarian match, 512 frame
    naive_uv_px512: np.ndarray  # (N, 8) 2D distance of prediction i to GT i, 512 frame
    dz_m: np.ndarray            # (N, 8) |Δz| of each GT corner's 2D match
    gt_z_m: np.ndarray          # (N, 8) GT depth, clamped at MIN_DEPTH_M
    scale: np.ndarray           # (N,) 512-frame pixels per original-image pixel
    nhd: np.ndarray             # (N,) NHD's mean form
    iou3d: np.ndarray           # (N,) IoU3D, NaN where either box is invalid


@dataclass(frozen=True)
class Metric:
    """A per-instance metric: how it is computed and pooled, its name, and the views that show it."""

    key: str
    label: str                  # as the paper names it
    unit: str                   # short, for table headers ("" for a ratio)
    unit_text: str              # in words, for plot axes
    higher_is_better: bool
    of: Callable[[Matched], np.ndarray]     # the (N,) values
    views: frozenset = frozenset()
    paper_table: int = 0        # compare's Table 1 (projected corners) or 2 (3D boxes); 0: in neither
    paper_unit: str | None = None   # the unit as the paper's tables print it, where not `unit`
    decimals: int = 3           # compare's fixed decimals
    pooled_max: bool = False    # pooled() also gives <key>_max
    at_most: tuple = ()         # pooled() also gives <key>_le_<t>, the fraction of instances at most t
    table_at_most: tuple = ()   # those of `at_most` eval's table shows, right after the metric
    zero_frac: bool = False     # pooled() also gives <key>_zero_frac, the fraction of instances at 0
    bound: float | None = None  # the largest value it can take (a plot's range), if any

    def column(self, sep: str = "\n") -> str:
        return f"{self.label}{sep}{self.unit}" if self.unit else self.label

    def axis(self) -> str:
        return f"{self.label} ({self.unit_text})" if self.unit_text else self.label

    def arrow(self) -> str:
        return "↑" if self.higher_is_better else "↓"


# The one table of metrics: a new one is one entry here, and every view that names it shows it.
# The letterbox's pixels are px512 by the paper's frame.
METRIC_TABLE = {m.key: m for m in (
    Metric("pag_uv_px512", "PAG_uv", "px512", "512-letterbox px", False, lambda e: e.uv_px512.mean(axis=1),
           frozenset({EVAL, PLOTS, WORST, DEMO, VAL}), paper_table=1, paper_unit="px", decimals=2),
    Metric("pag_uv_px", "PAG_uv", "px", "image px", False, lambda e: e.uv_px512.mean(axis=1) / e.scale,
           frozenset({EVAL, DEMO})),
    Metric("pag_uv_naive_px512", "PAG_uv naive", "px512", "512-letterbox px", False,
           lambda e: e.naive_uv_px512.mean(axis=1)),
    Metric("pag_d_pct", "PAG_d", "%", "%", False, lambda e: 100.0 * (e.dz_m / e.gt_z_m).mean(axis=1),
           frozenset({EVAL, PLOTS, DEMO, VAL}), paper_table=1, decimals=2),
    Metric("depth_abs_m", "|Δz|", "m", "m", False, lambda e: e.dz_m.mean(axis=1), frozenset({EVAL})),
    Metric("nhd", "NHD", "", "", False, lambda e: e.nhd, frozenset({EVAL, PLOTS, DEMO, VAL, CUBE_VAL}),
           paper_table=2, pooled_max=True, at_most=NHD_THRESHOLDS, table_at_most=(0.1,)),
    Metric("nhd_sum", "NHD (sum)", "", "", False, lambda e: 8.0 * e.nhd, paper_table=2),
    Metric("iou3d", "IoU3D", "", "", True, lambda e: np.where(np.isnan(e.iou3d), 0.0, np.minimum(e.iou3d, 1.0)),
           frozenset({EVAL, PLOTS, WORST, DEMO, VAL, CUBE_VAL}), paper_table=2, pooled_max=True, zero_frac=True,
           bound=1.0),
)}
METRICS = tuple(METRIC_TABLE)
MIN_DEPTH_M = 1e-3
# Larger per-instance errors (px, %, m, diagonals) are no measurement: no image-scale predictor is
# that far off unless it is broken, and a few such values would overflow or swamp a mean.
ABSURD = 1e15
CUBOID_TOL_DEG = 1.0


def shown(view: str) -> list[Metric]:
    """The metrics `view` shows, in the table's order (read when called, so that the table is the one place)."""
    return [m for m in METRIC_TABLE.values() if view in m.views]


def at_most_key(key: str, t: float) -> str:
    return f"{key}_le_{t:g}"


def unproject_letterboxed(uv_px512: np.ndarray, depth_m: np.ndarray, K: np.ndarray,
                          letterbox: np.ndarray) -> np.ndarray:
    """Corners (N, 8, 2) in 512-letterbox pixels + metric depths (N, 8) -> camera points (N, 8, 3).

    `letterbox` rows are samples.h5's (scale, pad_left, pad_top, unused); K is the original image's.
    """
    lb = np.asarray(letterbox, dtype=np.float64)
    uv_px = (np.asarray(uv_px512, dtype=np.float64) - lb[:, None, 1:3]) / lb[:, 0, None, None]
    return unproject(uv_px, depth_m, K)


def project_letterboxed(points_cam: np.ndarray, K: np.ndarray, letterbox: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera points (N, 8, 3) -> corners (N, 8, 2) in 512-letterbox pixels and their depths (N, 8) m."""
    lb = np.asarray(letterbox, dtype=np.float64)
    uv_px = project(points_cam, K)
    # a copy: callers overwrite some depths, which must not write through into their boxes
    return uv_px * lb[:, 0, None, None] + lb[:, None, 1:3], np.array(points_cam, dtype=np.float64)[..., 2]


def _gather(x: np.ndarray, index: np.ndarray) -> np.ndarray:
    return np.take_along_axis(x, index if x.ndim == 2 else index[..., None], axis=1)


def _cuboid_iou(points: np.ndarray, gt_box: np.ndarray, pred_box_cam, box_rows: np.ndarray, reference_yaw: bool,
                cuboid_tol_deg: float):
    """IoU3D's box per instance (the given box on `box_rows`, else the rectified points) and its IoU
    with GT: (cuboid (N, 8, 3), iou (N,) NaN where invalid, valid (N,), reason (N,) object)."""
    cuboid = np.full_like(points, np.nan)
    rectify = ~box_rows & np.isfinite(points).all(axis=(1, 2))
    cuboid[rectify] = rectify_cuboid(points[rectify], reference_yaw)
    if box_rows.any():
        box = np.asarray(pred_box_cam, dtype=np.float64)[box_rows]
        cuboid[box_rows] = np.take_along_axis(box, box3d_vertex_order(box)[0][..., None], axis=1)
    iou = box3d_overlap(cuboid, gt_box)[1]
    # A predicted box must be a cuboid as it is given; a rectified one is one by construction.
    why_pred = np.full(len(iou), "", dtype=object)
    why_pred[box_rows] = box3d_validity(cuboid[box_rows], right_angle_tol_deg=cuboid_tol_deg)[1]
    iou[why_pred != ""] = np.nan
    valid = ~np.isnan(iou)
    reason = np.full(len(iou), "", dtype=object)
    bad = np.flatnonzero(~valid)
    if bad.size:                                   # why, for the few that are invalid
        why_pred[bad] = np.where(box_rows[bad], why_pred[bad], box3d_validity(cuboid[bad])[1])
        why_gt = box3d_validity(gt_box[bad])[1]
        reason[bad] = np.where(why_pred[bad] == "", np.char.add("GT: ", why_gt.astype(str)),
                               np.char.add("prediction: ", why_pred[bad].astype(str)))
    return cuboid, iou, valid, reason


def _nhd(gt_box: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Hungarian matching of GT vertices to predicted points (N, 8) and the NHD: the matched
    distances' mean over the GT box's diagonal (N,)."""
    cost_3d = pairwise_distances(gt_box, points)
    match_3d = linear_assignment(cost_3d)
    dist_3d = np.take_along_axis(cost_3d, match_3d[..., None], axis=2)[..., 0]
    diagonal = pairwise_distances(gt_box, gt_box).max(axis=(1, 2))
    diagonal = np.where(diagonal < 1e-6, 1.0, diagonal)
    return match_3d, dist_3d.mean(axis=1) / diagonal


def to_paper_frame(pred_uv: np.ndarray, gt_uv: np.ndarray, letterbox: np.ndarray, frame_px: int):
    """Corners (N, 8, 2) and letterbox params (N, 4) of a `frame_px` letterbox, scaled to the paper's 512 frame."""
    k = PAPER_FRAME_PX / float(frame_px)
    return (np.asarray(pred_uv, dtype=np.float64) * k, np.asarray(gt_uv, dtype=np.float64) * k,
            np.asarray(letterbox, dtype=np.float64) * np.array([k, k, k, 1.0]))


def instance_metrics(pred_uv_px512: np.ndarray, pred_depth_m: np.ndarray, gt_uv_px512: np.ndarray,
                     gt_depth_m: np.ndarray, K: np.ndarray, letterbox: np.ndarray, gt_bbox3d_cam: np.ndarray,
                     reference_yaw: bool = True, pred_box_cam: np.ndarray | None = None,
                     is_box: np.ndarray | None = None, cuboid_tol_deg: float = CUBOID_TOL_DEG,
                     frame_px: int = PAPER_FRAME_PX) -> dict:
    """Per-instance metrics for N instances.

    pred_uv_px512 / gt_uv_px512 (N, 8, 2) in the letterbox frame of side `frame_px` (the model's
    input_size; GT in canonical order, the prediction in its own order), pred_depth_m / gt_depth_m
    (N, 8) metric depth per corner, K (N, 3, 3), letterbox (N, 4) for that frame, gt_bbox3d_cam
    (N, 8, 3) in Omni3D vertex order. Whatever `frame_px`, the `*_px512` metrics are measured after
    scaling to the paper's 512×512 frame, so a model run at 256 is scored on the paper's scale.

    Returns each metric of METRIC_TABLE as an (N,) array, plus `match_uv` (N, 8) (GT corner i ↔ predicted
    corner match_uv[i]), `match_3d` (N, 8) (GT vertex i ↔ predicted corner match_3d[i]),
    `pred_points_cam` (N, 8, 3) the unprojected corners, `pred_cuboid_cam` (N, 8, 3) the rectified
    box (Omni3D order), and `iou3d_valid` (N,) / `iou3d_invalid_reason` (N,) for that box vs GT.
    With `pred_box_cam` (N, 8, 3), a predicted box (corners in any order), the cuboid is that box
    (put in Omni3D vertex order) on the rows `is_box` (N,) (default: all), and the other rows'
    corners are rectified. The points (NHD) are always the unprojected corners: for a box the
    caller passes its projection, which unprojects to the box itself; for our own export, the free
    corners the box was fitted to.
    """
    pred_uv, gt_uv, letterbox = to_paper_frame(pred_uv_px512, gt_uv_px512, letterbox, frame_px)
    pred_z = np.asarray(pred_depth_m, dtype=np.float64)
    gt_z = np.maximum(np.asarray(gt_depth_m, dtype=np.float64), MIN_DEPTH_M)
    gt_box = np.asarray(gt_bbox3d_cam, dtype=np.float64)

    cost_uv = pairwise_distances(gt_uv, pred_uv)
    match_uv = linear_assignment(cost_uv)
    points = unproject_letterboxed(pred_uv, pred_z, K, letterbox)
    box_rows = np.zeros(len(points), dtype=bool) if pred_box_cam is None else (
        np.ones(len(points), dtype=bool) if is_box is None else np.asarray(is_box, dtype=bool))
    match_3d, nhd = _nhd(gt_box, points)
    cuboid, iou, valid, reason = _cuboid_iou(points, gt_box, pred_box_cam, box_rows, reference_yaw, cuboid_tol_deg)
    matched = Matched(uv_px512=np.take_along_axis(cost_uv, match_uv[..., None], axis=2)[..., 0],
                      naive_uv_px512=np.linalg.norm(pred_uv - gt_uv, axis=-1),
                      dz_m=np.abs(_gather(pred_z, match_uv) - gt_z), gt_z_m=gt_z, scale=letterbox[:, 0], nhd=nhd,
                      iou3d=iou)
    return {**{m.key: m.of(matched) for m in METRIC_TABLE.values()},
            "match_uv": match_uv, "match_3d": match_3d, "pred_points_cam": points, "pred_cuboid_cam": cuboid,
            "iou3d_valid": valid, "iou3d_invalid_reason": reason.astype(str)}


def invalid_values(values: np.ndarray) -> np.ndarray:
    """Per-instance values that are no measurement: not finite, or above ABSURD in magnitude."""
    v = np.asarray(values, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return ~np.isfinite(v) | (np.abs(v) > ABSURD)


def pooled(values: dict, rows: np.ndarray | None = None) -> dict:
    """Means over instances of each metric (those in `rows`, default all) with medians and rates.

    Keys: `n`; each metric's mean and `<metric>_median`; where its entry asks, `<metric>_max`,
    `<metric>_le_<t>` (fraction of all n instances at most t: `nhd_le_<t>` for t in NHD_THRESHOLDS)
    and `<metric>_zero_frac` (`iou3d_zero_frac`);
    `iou3d_invalid` (instances whose rectified or GT box is not a valid hexahedron, or whose
    predicted box is not a cuboid); `n_invalid` {metric: instances left out of its mean (module
    docstring)}. A mean over no valid instance is NaN (null in metrics.json).
    """
    sel = slice(None) if rows is None else rows
    out: dict = {"n": int(np.asarray(values["nhd"])[sel].shape[0])}
    n = out["n"] if out["n"] else float("nan")       # no instance (all missed): no rate either
    table = list(METRIC_TABLE.values())
    every = {m.key: np.asarray(values[m.key], dtype=np.float64)[sel] for m in table}
    ok = {key: v[~invalid_values(v)] for key, v in every.items()}
    for key, v in ok.items():
        out[key] = float(v.mean()) if v.size else float("nan")
        out[f"{key}_median"] = float(np.median(v)) if v.size else float("nan")
    for m in (m for m in table if m.pooled_max):
        out[f"{m.key}_max"] = float(ok[m.key].max()) if ok[m.key].size else float("nan")
    for m in table:
        out.update({at_most_key(m.key, t): float((every[m.key] <= t).sum() / n) for t in m.at_most})
    for m in (m for m in table if m.zero_frac):
        out[f"{m.key}_zero_frac"] = float((every[m.key] == 0).sum() / n)
    out["iou3d_invalid"] = int((~np.asarray(values["iou3d_valid"], dtype=bool)[sel]).sum())
    out["n_invalid"] = {key: int(every[key].size - v.size) for key, v in ok.items()} | {"iou3d": out["iou3d_invalid"]}
    return out


def summarize(values: dict, datasets: np.ndarray, all_datasets: np.ndarray | None = None) -> dict:
    """metrics.json's layout: {"datasets": {name: pooled block, ...}, "total": pooled block}.

    `datasets` (N,) names the scored instances' sources. With `all_datasets`, the sources of every
    instance that should have been scored (N of them matched or predicted), each block also gets
    `n_missed`, and a source whose every instance was missed still has its block (n 0).
    """
    datasets = np.asarray(datasets).astype(str)
    every = datasets if all_datasets is None else np.asarray(all_datasets).astype(str)
    out = {"datasets": {name: pooled(values, datasets == name) for name in sorted(set(every.tolist()))},
           "total": pooled(values)}
    if all_datasets is not None:
        for name, block in out["datasets"].items():
            block["n_missed"] = int((every == name).sum() - (datasets == name).sum())
        out["total"]["n_missed"] = int(every.size - datasets.size)
    return out
