"""Another model's predictions for `moca3d eval --predictions FILE`: JSON lines, one per annotation.

Each line is an object with `ann_id` and either
  `corners_px` [[u, v] × 8] (original image pixels) + `depths_m` [d × 8] (metric depth per corner), or
  `bbox3d_cam` [[x, y, z] × 8] (metres, camera frame), projected with the annotation's K for PAG and
  NHD and scored as the box it is for IoU3D (it must be a cuboid; its corners may come in any order).
Corner order is free (the metrics match corners). Other keys (scores, categories) are ignored.
Every problem is a MocaError naming the file and line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..bounded import JSONError, iter_lines, loads_json
from ..errors import MocaError, where
from ..geometry import project


@dataclass
class Predictions:
    """P checked records in file order. Corner records fill `corners_px` (P, 8, 2) and `depths_m`
    (P, 8); box records (`is_box`) fill `bbox3d_cam` (P, 8, 3); the other fields are NaN. `line` is
    the 1-based line each came from."""

    path: Path
    ann_id: np.ndarray
    corners_px: np.ndarray
    depths_m: np.ndarray
    bbox3d_cam: np.ndarray
    is_box: np.ndarray
    line: np.ndarray


def _matrix(record: dict, key: str, shape: tuple, path: Path, line: int) -> np.ndarray:
    value = record[key]
    ok = isinstance(value, list) and len(value) == shape[0]
    if ok and len(shape) == 2:
        ok = all(isinstance(row, list) and len(row) == shape[1] for row in value)
    flat = [x for row in value for x in row] if ok and len(shape) == 2 else (value if ok else [])
    if not ok or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in flat):
        want = " × ".join(str(s) for s in shape)
        raise MocaError(f"{where(path, f'line {line}', key)}: expected {want} numbers"
                        + (f" ([[…] × {shape[0]}])" if len(shape) == 2 else f" ([… × {shape[0]}])"))
    if not all(math.isfinite(x) for x in flat):
        raise MocaError(f"{where(path, f'line {line}', key)}: contains NaN or infinity")
    return np.asarray(value, dtype=np.float64)


def _parse(text: str, path: Path, line: int):
    try:
        record = loads_json(text)
    except JSONError as exc:
        at = f" at column {exc.colno}" if exc.colno is not None else ""
        raise MocaError(f"{where(path, f'line {line}')}: not valid JSON ({exc.msg}{at})") from None
    if not isinstance(record, dict):
        raise MocaError(f"{where(path, f'line {line}')}: expected a JSON object "
                        '{"ann_id": …, "corners_px": …, "depths_m": …} or {"ann_id": …, "bbox3d_cam": …}')
    ann_id = record.get("ann_id")
    if ann_id is None:
        raise MocaError(f"{where(path, f'line {line}', 'ann_id')}: missing")
    if isinstance(ann_id, bool) or not isinstance(ann_id, int) or not -2 ** 63 <= ann_id < 2 ** 63:
        raise MocaError(f"{where(path, f'line {line}', 'ann_id')}: expected an integer annotation id, got {ann_id!r}")
    has_box, has_corners, has_depths = "bbox3d_cam" in record, "corners_px" in record, "depths_m" in record
    if has_box and (has_corners or has_depths):
        raise MocaError(f"{where(path, f'line {line}')}: give either bbox3d_cam or corners_px + depths_m, not both")
    if has_box:
        box = _matrix(record, "bbox3d_cam", (8, 3), path, line)
        if (box[:, 2] <= 0).any():
            raise MocaError(f"{where(path, f'line {line}', 'bbox3d_cam')}: a corner has z ≤ 0 (behind the camera); "
                            f"it cannot be projected")
        return ann_id, None, None, box
    if not (has_corners and has_depths):
        missing = "depths_m" if has_corners else "corners_px" if has_depths else "corners_px + depths_m (or bbox3d_cam)"
        raise MocaError(f"{where(path, f'line {line}')}: field {missing} missing")
    corners = _matrix(record, "corners_px", (8, 2), path, line)
    depths = _matrix(record, "depths_m", (8,), path, line)
    if (depths <= 0).any():
        raise MocaError(f"{where(path, f'line {line}', 'depths_m')}: depths must be > 0 metres")
    return ann_id, corners, depths, None


def read_predictions(path: str | Path) -> Predictions:
    """Parse and check every line (blank lines are skipped); a repeated ann_id is an error."""
    path = Path(path)
    if not path.is_file():
        raise MocaError(f"{path}: predictions file not found")
    ids, corners, depths, boxes, is_box, lines = [], [], [], [], [], []
    first_line: dict[int, int] = {}
    nan8 = np.full(8, np.nan)
    try:
        for n, raw in iter_lines(path, "predictions file"):
            text = raw.decode("utf-8")
            if not text.strip():
                continue
            ann_id, c, d, b = _parse(text, path, n)
            if ann_id in first_line:
                raise MocaError(f"{where(path, f'line {n}', 'ann_id')}: {ann_id} already predicted on line "
                                f"{first_line[ann_id]}; give one line per annotation")
            first_line[ann_id] = n
            ids.append(ann_id)
            corners.append(c if c is not None else np.full((8, 2), np.nan))
            depths.append(d if d is not None else nan8)
            boxes.append(b if b is not None else np.full((8, 3), np.nan))
            is_box.append(b is not None)
            lines.append(n)
    except UnicodeDecodeError:
        raise MocaError(f"{path}: not UTF-8 text; expected JSON lines") from None
    if not ids:
        raise MocaError(f"{path}: no predictions (empty file); expected one JSON object per line")
    return Predictions(path, np.array(ids, dtype=np.int64), np.array(corners), np.array(depths), np.array(boxes),
                       np.array(is_box), np.array(lines, dtype=np.int64))


def align_predictions(preds: Predictions, ann_id: np.ndarray, K: np.ndarray, split: str):
    """Predictions in the row order of `ann_id` (the evaluated annotations, with their K (M, 3, 3)).

    Returns (corners_px (M, 8, 2) original pixels, depths_m (M, 8), bbox3d_cam (M, 8, 3), is_box (M,)):
    a box line's corners are its box projected with the annotation's K (the box itself is scored as a
    box, bbox3d_cam is NaN on corner lines). A prediction for an annotation that is not evaluated, or
    an evaluated annotation without one, is an error.
    """
    ann_id = np.asarray(ann_id, dtype=np.int64)
    order = np.argsort(ann_id, kind="stable")
    pos = np.searchsorted(ann_id[order], preds.ann_id)
    pos = np.minimum(pos, len(ann_id) - 1)
    known = ann_id[order][pos] == preds.ann_id
    if not known.all():
        i = int(np.flatnonzero(~known)[0])
        raise MocaError(f"{where(preds.path, f'line {preds.line[i]}', 'ann_id')}: {preds.ann_id[i]} is not an "
                        f"annotation of split '{split}' of the prepared artifact ({len(ann_id)} annotations)")
    rows = order[pos]
    covered = np.zeros(len(ann_id), dtype=bool)
    covered[rows] = True
    if not covered.all():
        missing = ann_id[~covered]
        raise MocaError(f"{preds.path}: no prediction for {missing.size} of the {len(ann_id)} annotations of split "
                        f"'{split}' (first: ann_id {missing[0]}); give one line per annotation")
    corners = np.empty((len(ann_id), 8, 2))
    depths = np.empty((len(ann_id), 8))
    corners[rows], depths[rows] = preds.corners_px, preds.depths_m
    boxes = np.full((len(ann_id), 8, 3), np.nan)
    is_box = np.zeros(len(ann_id), dtype=bool)
    boxes[rows], is_box[rows] = preds.bbox3d_cam, preds.is_box
    if is_box.any():
        corners[is_box] = project(boxes[is_box], np.asarray(K, dtype=np.float64)[is_box])
        depths[is_box] = boxes[is_box][..., 2]
    return corners, depths, boxes, is_box
