"""MoCA3D's evaluation metrics, per instance and pooled (no I/O; numpy, float64).

Per instance (one annotation), with the reference's definitions (spec/data_eval.md §e):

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

A predictor that outputs a box (MoCA3D-Cube) passes it as `pred_box_cam`: NHD then matches its
corners and IoU3D takes the box itself, with no rectification; PAG uses its projection.

Pooling is over instances (a dataset's instances; all instances for the total), as the reference:
the total is instance-weighted, not a mean of dataset means.
"""

from __future__ import annotations

import numpy as np

from .geometry.camera import project, unproject
from .geometry.cuboid import linear_assignment, pairwise_distances, rectify_cuboid
from .geometry.iou3d import box3d_overlap, box3d_validity

METRICS = ("pag_uv_px512", "pag_uv_px", "pag_uv_naive_px512", "pag_d_pct", "depth_abs_m", "nhd", "nhd_sum", "iou3d")
NHD_THRESHOLDS = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0)
MIN_DEPTH_M = 1e-3


def nhd_threshold_key(t: float) -> str:
    return f"nhd_le_{t:g}"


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
    return uv_px * lb[:, 0, None, None] + lb[:, None, 1:3], np.asarray(points_cam, dtype=np.float64)[..., 2]


def _gather(x: np.ndarray, index: np.ndarray) -> np.ndarray:
    return np.take_along_axis(x, index if x.ndim == 2 else index[..., None], axis=1)


def instance_metrics(pred_uv_px512: np.ndarray, pred_depth_m: np.ndarray, gt_uv_px512: np.ndarray,
                     gt_depth_m: np.ndarray, K: np.ndarray, letterbox: np.ndarray, gt_bbox3d_cam: np.ndarray,
                     reference_yaw: bool = True, pred_box_cam: np.ndarray | None = None) -> dict:
    """Per-instance metrics for N instances.

    pred_uv_px512 / gt_uv_px512 (N, 8, 2) in the 512 letterbox frame (GT in canonical order, the
    prediction in its own order), pred_depth_m / gt_depth_m (N, 8) metric depth per corner,
    K (N, 3, 3), letterbox (N, 4), gt_bbox3d_cam (N, 8, 3) in Omni3D vertex order.

    Returns each name in METRICS as an (N,) array, plus `match_uv` (N, 8) (GT corner i ↔ predicted
    corner match_uv[i]), `match_3d` (N, 8) (GT vertex i ↔ predicted corner match_3d[i]),
    `pred_points_cam` (N, 8, 3) the unprojected corners, `pred_cuboid_cam` (N, 8, 3) the rectified
    box (Omni3D order), and `iou3d_valid` (N,) / `iou3d_invalid_reason` (N,) for that box vs GT.
    With `pred_box_cam` (N, 8, 3), a predicted box in Omni3D vertex order, the points and the
    cuboid are that box.
    """
    pred_uv = np.asarray(pred_uv_px512, dtype=np.float64)
    gt_uv = np.asarray(gt_uv_px512, dtype=np.float64)
    pred_z = np.asarray(pred_depth_m, dtype=np.float64)
    gt_z = np.maximum(np.asarray(gt_depth_m, dtype=np.float64), MIN_DEPTH_M)
    gt_box = np.asarray(gt_bbox3d_cam, dtype=np.float64)
    scale = np.asarray(letterbox, dtype=np.float64)[:, 0]

    cost_uv = pairwise_distances(gt_uv, pred_uv)
    match_uv = linear_assignment(cost_uv)
    dist_uv = np.take_along_axis(cost_uv, match_uv[..., None], axis=2)[..., 0]
    naive_uv = np.linalg.norm(pred_uv - gt_uv, axis=-1)
    dz = np.abs(_gather(pred_z, match_uv) - gt_z)

    points = (unproject_letterboxed(pred_uv, pred_z, K, letterbox) if pred_box_cam is None
              else np.asarray(pred_box_cam, dtype=np.float64))
    cost_3d = pairwise_distances(gt_box, points)
    match_3d = linear_assignment(cost_3d)
    dist_3d = np.take_along_axis(cost_3d, match_3d[..., None], axis=2)[..., 0]
    diagonal = pairwise_distances(gt_box, gt_box).max(axis=(1, 2))
    diagonal = np.where(diagonal < 1e-6, 1.0, diagonal)
    nhd = dist_3d.mean(axis=1) / diagonal

    if pred_box_cam is None:
        finite = np.isfinite(points).all(axis=(1, 2))
        cuboid = np.full_like(points, np.nan)
        cuboid[finite] = rectify_cuboid(points[finite], reference_yaw)
    else:
        cuboid = points
    iou = box3d_overlap(cuboid, gt_box)[1]
    valid = ~np.isnan(iou)
    reason = np.full(len(iou), "", dtype=object)
    bad = np.flatnonzero(~valid)
    if bad.size:                                   # why, for the few that are invalid
        ok_pred, why_pred = box3d_validity(cuboid[bad])
        why_gt = box3d_validity(gt_box[bad])[1]
        reason[bad] = np.where(ok_pred, np.char.add("GT: ", why_gt), np.char.add("prediction: ", why_pred))

    return {
        "pag_uv_px512": dist_uv.mean(axis=1),
        "pag_uv_px": dist_uv.mean(axis=1) / scale,
        "pag_uv_naive_px512": naive_uv.mean(axis=1),
        "pag_d_pct": 100.0 * (dz / gt_z).mean(axis=1),
        "depth_abs_m": dz.mean(axis=1),
        "nhd": nhd,
        "nhd_sum": 8.0 * nhd,
        "iou3d": np.where(np.isnan(iou), 0.0, np.minimum(iou, 1.0)),
        "match_uv": match_uv,
        "match_3d": match_3d,
        "pred_points_cam": points,
        "pred_cuboid_cam": cuboid,
        "iou3d_valid": valid,
        "iou3d_invalid_reason": reason.astype(str),
    }


def pooled(values: dict, rows: np.ndarray | None = None) -> dict:
    """Means over instances of each metric (those in `rows`, default all) with medians and rates.

    Keys: `n`; each metric's mean and `<metric>_median`; `nhd_max`, `iou3d_max`;
    `nhd_le_<t>` for t in NHD_THRESHOLDS (fraction of instances); `iou3d_zero_frac`;
    `iou3d_invalid` (instances whose rectified or GT box is not a valid hexahedron).
    Non-finite values (a model that output NaN) are left out of the means and medians.
    """
    sel = slice(None) if rows is None else rows
    out: dict = {"n": int(np.asarray(values["nhd"])[sel].shape[0])}
    for key in METRICS:
        v = np.asarray(values[key], dtype=np.float64)[sel]
        v = v[np.isfinite(v)]
        out[key] = float(v.mean()) if v.size else float("nan")
        out[f"{key}_median"] = float(np.median(v)) if v.size else float("nan")
    nhd = np.asarray(values["nhd"], dtype=np.float64)[sel]
    iou = np.asarray(values["iou3d"], dtype=np.float64)[sel]
    n = max(out["n"], 1)
    out["nhd_max"] = float(np.nanmax(nhd)) if out["n"] else float("nan")
    out["iou3d_max"] = float(np.nanmax(iou)) if out["n"] else float("nan")
    for t in NHD_THRESHOLDS:
        out[nhd_threshold_key(t)] = float((nhd <= t).sum() / n)
    out["iou3d_zero_frac"] = float((iou == 0).sum() / n)
    out["iou3d_invalid"] = int((~np.asarray(values["iou3d_valid"], dtype=bool)[sel]).sum())
    return out


def summarize(values: dict, datasets: np.ndarray) -> dict:
    """metrics.json's layout: {"datasets": {name: pooled block, ...}, "total": pooled block}."""
    datasets = np.asarray(datasets).astype(str)
    return {"datasets": {name: pooled(values, datasets == name) for name in sorted(set(datasets.tolist()))},
            "total": pooled(values)}
