"""Omni3D's detection metrics, AP2D and AP3D, as its evaluator computes them (pure numpy, no I/O).

Omni3D scores detections with COCO's protocol (pycocotools' COCOeval, subclassed in Cube R-CNN's
`cubercnn/evaluation/omni3d_evaluation.py`); this module is that computation on arrays:

* per image and category the 100 highest-scoring detections, in descending score; each takes, at
  every IoU threshold, the still unmatched GT of highest IoU ≥ the threshold, a non-ignored GT
  before an ignored one (ties: the later GT, as COCOeval's loop); a detection matched to an
  ignored GT, or unmatched with its range value outside the range, is ignored;
* 2D: box IoU, thresholds 0.50:0.05:0.95, ranges by box area (all, small < 32², medium < 96², large);
  3D: exact 3D box IoU (geometry.box3d_overlap), thresholds 0.05:0.05:0.50, ranges by depth
  (all, near 0-10 m, medium 10-35 m, far > 35 m), GT by its centre's z, a detection by its `depth`;
* with proximity evaluation (Omni3D's for sources that are not exhaustively annotated, Objectron
  and SUN RGB-D) only GT with 2D IoU > 0.3 can be matched, and a detection near no GT is ignored;
* accumulation per category over images: detections in descending score (stable), the precision
  envelope sampled at 101 recall points; a category's AP is the mean over thresholds and recall
  points; a summary is the mean over categories that have non-ignored GT (−1 cells left out).

Values are fractions here; callers print percent, as Omni3D does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry.iou3d import box3d_overlap, box3d_validity

RECALL_POINTS = np.linspace(0.0, 1.0, 101)
MAX_DETS = 100
PROXIMITY_IOU = 0.3
MODES = {
    "2D": {"thresholds": np.linspace(0.5, 0.95, 10), "ranges": [(0.0, 1e10), (0.0, 32.0 ** 2), (32.0 ** 2, 96.0 ** 2),
                                                                  (96.0 ** 2, 1e10)],
           "range_names": ("all", "small", "medium", "large")},
    "3D": {"thresholds": np.linspace(0.05, 0.5, 10), "ranges": [(0.0, 1e5), (0.0, 10.0), (10.0, 35.0), (35.0, 1e5)],
           "range_names": ("all", "near", "medium", "far")},
}


@dataclass
class Boxes:
    """N boxes of one side (GT or detections): per box its image, category, 2D box (x1, y1, x2, y2 px),
    3D box (N, 8, 3) or None, range value (box area px² in 2D, depth m in 3D), score (detections)
    and ignore flag (GT)."""

    image: np.ndarray
    category: np.ndarray
    box2d_xyxy: np.ndarray
    box3d: np.ndarray | None
    range_value: np.ndarray
    score: np.ndarray | None = None
    ignore: np.ndarray | None = None


@dataclass
class Matches:
    """Per detection, for every (range, threshold): matched (A, T, D), ignored (A, T, D) and its GT;
    per GT: ignored (A, G). Detections beyond the 100 of their image and category are `kept` False."""

    det_matched: np.ndarray
    det_ignored: np.ndarray
    gt_ignored: np.ndarray
    kept: np.ndarray
    det_gt: np.ndarray         # (A, T, D) the matched GT's index, -1 where none


def _groups(image: np.ndarray, category: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    keys = np.stack([np.asarray(image, np.int64), np.asarray(category, np.int64)], axis=1)
    uniq, inverse = np.unique(keys, axis=0, return_inverse=True)
    return uniq, inverse.reshape(-1)


def _det_order(det: Boxes, det_group: np.ndarray, max_dets: int) -> np.ndarray:
    """Detections by group, then descending score (stable in file order), each group cut at max_dets."""
    order = np.lexsort((np.arange(det_group.size), -np.asarray(det.score, np.float64), det_group))
    g = det_group[order]
    first = np.searchsorted(g, g, side="left")
    rank = np.arange(g.size) - first
    return order[rank < max_dets]


def _pair_iou(gt: Boxes, det: Boxes, gi: np.ndarray, di: np.ndarray, mode: str) -> np.ndarray:
    """IoU of the pairs (gt gi[k], det di[k]); an invalid 3D box overlaps nothing."""
    if mode == "2D":
        a, b = gt.box2d_xyxy[gi], det.box2d_xyxy[di]
        w = np.clip(np.minimum(a[:, 2], b[:, 2]) - np.maximum(a[:, 0], b[:, 0]), 0, None)
        h = np.clip(np.minimum(a[:, 3], b[:, 3]) - np.maximum(a[:, 1], b[:, 1]), 0, None)
        inter = w * h
        union = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]) + (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]) - inter
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)
    # each box checked once, not once per pair it is in
    valid = box3d_validity(gt.box3d)[0][gi] & box3d_validity(det.box3d)[0][di]
    return np.nan_to_num(box3d_overlap(gt.box3d[gi], det.box3d[di], valid=valid)[1], nan=0.0)


def _in_range(values: np.ndarray, ranges) -> np.ndarray:
    v = np.asarray(values, np.float64)
    return np.stack([(v >= lo) & (v <= hi) for lo, hi in ranges])


def _greedy(iou: np.ndarray, gt_ig: np.ndarray, valid_gt: np.ndarray, thresholds: np.ndarray):
    """COCO's assignment for a batch of groups: iou (n, D, G), gt_ig (A, n, G), valid_gt (n, G) ->
    the matched GT index per detection (A, T, n, D), −1 where none."""
    n, d_max, g_max = iou.shape
    a_n, t_n = gt_ig.shape[0], thresholds.size
    taken = np.zeros((a_n, t_n, n, g_max), dtype=bool)
    match = np.full((a_n, t_n, n, d_max), -1, dtype=np.int64)
    thr = np.minimum(thresholds, 1 - 1e-10)[None, :, None, None]
    rev = np.arange(g_max)[::-1]
    for r in range(d_max):
        cand = (iou[None, None, :, r, :] >= thr) & ~taken & valid_gt[None, None]
        best = None
        for ignored in (False, True):
            c = cand & (gt_ig[:, None] == ignored)
            score = np.where(c, iou[None, None, :, r, :], -1.0)
            # the last GT of the highest IoU: COCOeval replaces its best on equal IoU
            last = g_max - 1 - np.argmax(score[..., rev] >= score.max(axis=-1, keepdims=True), axis=-1)
            pick = np.where(c.any(axis=-1), last, -1)
            best = pick if best is None else np.where(best >= 0, best, pick)
        match[..., r] = best
        a_i, t_i, n_i = np.nonzero(best >= 0)
        taken[a_i, t_i, n_i, best[a_i, t_i, n_i]] = True
    return match


def _ranges(start: np.ndarray, count: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The concatenated index ranges start[j]:start[j]+count[j]: (index, j, offset within the range)."""
    j = np.repeat(np.arange(count.size), count)
    offset = np.arange(j.size) - np.repeat(np.cumsum(count) - count, count)
    return start[j] + offset, j, offset


def _pairs(g_count: np.ndarray, g_start: np.ndarray, det_group: np.ndarray):
    """Every (detection, GT) pair of a group, detections in their order: (det position, gt position, gt slot)."""
    reps = g_count[det_group]
    det_pos = np.repeat(np.arange(det_group.size), reps)
    block = np.repeat(np.cumsum(reps) - reps, reps)
    slot = np.arange(det_pos.size) - block
    return det_pos, g_start[det_group[det_pos]] + slot, slot


def match(gt: Boxes, det: Boxes, mode: str, proximity_images: np.ndarray | None = None,
          cells_per_batch: int = 1 << 21, thresholds: np.ndarray | None = None, ranges: list | None = None,
          max_dets: int = MAX_DETS) -> Matches:
    """COCO's per-image assignment for every range and threshold of `mode` (module docstring); IoU
    is 2D or 3D as `mode` says, `thresholds` / `ranges` / `max_dets` replace the mode's.

    `proximity_images`: image ids evaluated with proximity (Omni3D's non-exhaustive sources)."""
    spec = MODES[mode]
    thresholds = spec["thresholds"] if thresholds is None else np.asarray(thresholds, np.float64)
    ranges = spec["ranges"] if ranges is None else ranges
    keys, inverse = _groups(np.concatenate([gt.image, det.image]), np.concatenate([gt.category, det.category]))
    gt_group, det_group_all = inverse[:gt.image.size], inverse[gt.image.size:]
    n_groups = len(keys)
    gt_order = np.argsort(gt_group, kind="stable")
    det_order = _det_order(det, det_group_all, max_dets)
    gg, dg = gt_group[gt_order], det_group_all[det_order]
    g_count = np.bincount(gg, minlength=n_groups)
    d_count = np.bincount(dg, minlength=n_groups)
    g_start = np.concatenate([[0], np.cumsum(g_count)[:-1]])
    det_pos, gt_pos, pair_gslot = _pairs(g_count, g_start, dg)
    iou = _pair_iou(gt, det, gt_order[gt_pos], det_order[det_pos], mode)
    prox = np.zeros(n_groups, dtype=bool) if proximity_images is None else np.isin(keys[:, 0], proximity_images)
    near = np.ones(iou.size, dtype=bool)
    pair_prox = prox[dg[det_pos]]
    if pair_prox.any():
        near[pair_prox] = _pair_iou(gt, det, gt_order[gt_pos[pair_prox]], det_order[det_pos[pair_prox]],
                                    "2D") > PROXIMITY_IOU
    gt_out = ~_in_range(gt.range_value[gt_order], ranges) | np.asarray(gt.ignore, bool)[gt_order][None]
    det_out = ~_in_range(det.range_value[det_order], ranges)
    det_far = prox[dg] & ~np.bincount(det_pos, weights=near, minlength=dg.size).astype(bool)

    a_n, t_n = len(ranges), thresholds.size
    matched_sorted, ignored_sorted, gt_sorted = _assign(g_count, d_count, g_start, pair_gslot, iou, near, gt_out,
                                                        thresholds, cells_per_batch)
    ignored_sorted |= det_far[None, None]
    # a detection whose group has no GT is unmatched; out of range it is ignored
    ignored_sorted |= ~matched_sorted & det_out[:, None, :]
    det_matched = np.zeros((a_n, t_n, det.image.size), dtype=bool)
    det_ignored = np.zeros((a_n, t_n, det.image.size), dtype=bool)
    det_matched[..., det_order] = matched_sorted
    det_ignored[..., det_order] = ignored_sorted
    gt_ignored = np.zeros((a_n, gt.image.size), dtype=bool)
    gt_ignored[:, gt_order] = gt_out
    kept = np.zeros(det.image.size, dtype=bool)
    kept[det_order] = True
    det_gt = np.full((a_n, t_n, det.image.size), -1, dtype=np.int64)
    if gt_order.size:
        det_gt[..., det_order] = np.where(gt_sorted >= 0, gt_order[np.maximum(gt_sorted, 0)], -1)
    return Matches(det_matched, det_ignored, gt_ignored, kept, det_gt)


def _assign(g_count, d_count, g_start, pair_gslot, iou, near, gt_out, thresholds, cells_per_batch):
    """Every group with GT and detections, in batches of similar size: (matched, ignored, GT slot) per
    (range, threshold, detection in sorted order)."""
    shape = (gt_out.shape[0], thresholds.size, int(d_count.sum()))
    matched_sorted, ignored_sorted = np.zeros(shape, dtype=bool), np.zeros(shape, dtype=bool)
    gt_sorted = np.full(shape, -1, dtype=np.int64)
    busy = np.flatnonzero((g_count > 0) & (d_count > 0))
    busy = busy[np.lexsort((d_count[busy], g_count[busy]))]
    det_start = np.concatenate([[0], np.cumsum(d_count)[:-1]])
    pair_start = np.concatenate([[0], np.cumsum(d_count * g_count)[:-1]])
    d_bound = int(d_count.max()) if d_count.size else 1
    i = 0
    while i < busy.size:
        g_min = int(g_count[busy[i]])
        chunk = busy[i:i + max(1, cells_per_batch // (g_min * d_bound))]
        chunk = chunk[g_count[chunk] <= 2 * g_min]         # padding to twice the smallest at most
        size = chunk.size
        _match_batch(chunk, int(g_count[chunk].max()), int(d_count[chunk].max()), g_count, d_count, g_start,
                     det_start, pair_start, pair_gslot, iou, near, gt_out, thresholds, matched_sorted,
                     ignored_sorted, gt_sorted)
        i += size
    return matched_sorted, ignored_sorted, gt_sorted


def _match_batch(chunk, g_max, d_max, g_count, d_count, g_start, det_start, pair_start, pair_gslot, iou, near,
                 gt_out, thresholds, matched_sorted, ignored_sorted, gt_sorted) -> None:
    """Pad the groups of `chunk` to (n, d_max, g_max), assign, and write their detections' results."""
    n = chunk.size
    p, j, k = _ranges(pair_start[chunk], d_count[chunk] * g_count[chunk])
    padded = np.full((n, d_max, g_max), -1.0)
    padded[j, k // g_count[chunk][j], pair_gslot[p]] = np.where(near[p], iou[p], -1.0)
    gpos, gj, gk = _ranges(g_start[chunk], g_count[chunk])
    valid_gt = np.zeros((n, g_max), dtype=bool)
    valid_gt[gj, gk] = True
    gt_ig = np.zeros((gt_out.shape[0], n, g_max), dtype=bool)
    gt_ig[:, gj, gk] = gt_out[:, gpos]
    m = _greedy(padded, gt_ig, valid_gt, thresholds)
    dpos, dj, dk = _ranges(det_start[chunk], d_count[chunk])
    got = m[:, :, dj, dk]                                             # (A, T, n_det)
    hit = got >= 0
    matched_sorted[:, :, dpos] = hit
    a_i = np.arange(gt_out.shape[0])[:, None, None]
    ig = gt_out[a_i, g_start[chunk][dj][None, None] + np.maximum(got, 0)]
    ignored_sorted[:, :, dpos] = hit & ig
    gt_sorted[:, :, dpos] = np.where(hit, g_start[chunk][dj][None, None] + got, -1)


def _precision_curve(matched: np.ndarray, ignored: np.ndarray, n_gt: int) -> np.ndarray:
    """(T, n) matched/ignored flags of detections in descending score -> (T, R) precision at the recall points."""
    tp = np.cumsum(matched & ~ignored, axis=1, dtype=np.float64)
    fp = np.cumsum(~matched & ~ignored, axis=1, dtype=np.float64)
    recall = tp / n_gt
    precision = tp / (fp + tp + np.spacing(1))
    envelope = np.maximum.accumulate(precision[:, ::-1], axis=1)[:, ::-1]
    out = np.zeros((matched.shape[0], RECALL_POINTS.size))
    for t in range(matched.shape[0]):
        idx = np.searchsorted(recall[t], RECALL_POINTS, side="left")
        ok = idx < recall.shape[1]
        out[t, ok] = envelope[t, idx[ok]]
    return out


def accumulate(gt: Boxes, det: Boxes, m: Matches, categories: np.ndarray, images: np.ndarray | None = None):
    """Precision (T, R, K, A) over the detections and GT of `images` (default all), −1 where a category
    has no non-ignored GT in a range; `categories` (K,) fixes the K order."""
    t_n = m.det_matched.shape[1]
    a_n = m.gt_ignored.shape[0]
    precision = -np.ones((t_n, RECALL_POINTS.size, categories.size, a_n))
    gt_in = np.ones(gt.image.size, bool) if images is None else np.isin(gt.image, images)
    det_in = m.kept & (True if images is None else np.isin(det.image, images))
    # COCOeval's order: images ascending, within an image by score (stable), then a stable sort on score
    img_rank = np.unique(det.image, return_inverse=True)[1].reshape(-1)
    for k, cat in enumerate(categories.tolist()):
        g = gt_in & (gt.category == cat)
        d = np.flatnonzero(det_in & (det.category == cat))
        d = d[np.lexsort((d, -det.score[d], img_rank[d]))]
        d = d[np.argsort(-det.score[d], kind="mergesort")]
        for a in range(a_n):
            n_gt = int((~m.gt_ignored[a, g]).sum())
            if n_gt:
                precision[:, :, k, a] = _precision_curve(m.det_matched[a][:, d], m.det_ignored[a][:, d], n_gt)
    return precision


def summarize(precision: np.ndarray, mode: str) -> dict:
    """The evaluator's summary (fractions; NaN where no cell is defined): AP over all thresholds, at
    the three thresholds it prints (2D: 50/75/95, 3D: 15/25/50), per range, and per category (K,)."""
    spec = MODES[mode]

    def mean(cells):
        cells = cells[cells > -1]
        return float(cells.mean()) if cells.size else float("nan")

    out = {"AP": mean(precision[..., 0])}
    for thr in ((0.5, 0.75, 0.95) if mode == "2D" else (0.15, 0.25, 0.5)):
        t = np.flatnonzero(np.isclose(spec["thresholds"], thr))
        out[f"AP{round(thr * 100)}"] = mean(precision[t][..., 0])
    for a, name in enumerate(spec["range_names"][1:], start=1):
        out[f"AP_{name}"] = mean(precision[..., a])
    out["per_category"] = [mean(precision[:, :, k, 0]) for k in range(precision.shape[2])]
    return out
