"""Omni3D evaluator predictions (what Cube R-CNN, OVMono3D and DetAny3D write): read, match, write.

A list with one entry per image, `{"image_id", "K", "width", "height", "instances": [{"image_id",
"category_id", "bbox": [x1, y1, x2, y2] (pixels), "score", "depth", "bbox3D": [[x, y, z] × 8]
(metres, camera frame, Omni3D vertex order)}]}`, as JSON or as a torch-saved `.pth` (loaded with
`weights_only=True`; numpy arrays inside are allowed, nothing else). Our own export adds
`corners_px` [[u, v] × 8] and `depths_m` [d × 8] to each instance — MoCA3D's free corners, which
its PAG and NHD are computed on — and the reader uses them when present; other keys are ignored.

Each image's instances are matched to that image's ground truth by 2D IoU between `bbox` and the
GT tight box (Hungarian on IoU, pairs below the threshold dropped), optionally only within a
category. Every problem is a MocaError naming the file, the entry and the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..bounded import JSONError, loads_json, read_bytes
from ..errors import MocaError, where
from ..geometry import box2d_iou
from .omni3d import parse_json

TORCH_SUFFIXES = (".pth", ".pt")
# Globals a torch-saved file may need beyond torch's own: those numpy uses to pickle arrays and scalars.
_NUMPY_GLOBALS = ("numpy.core.multiarray._reconstruct", "numpy._core.multiarray._reconstruct", "numpy.ndarray",
                  "numpy.dtype", "numpy.core.multiarray.scalar", "numpy._core.multiarray.scalar")


@dataclass
class Omni3DPredictions:
    """P predicted instances, flattened over the images; `entry`/`instance` say where each came from."""

    path: Path
    image_id: np.ndarray          # (P,) int64
    bbox_px: np.ndarray           # (P, 4) x1, y1, x2, y2
    category_id: np.ndarray       # (P,) int64, -1 where not given
    score: np.ndarray             # (P,)
    bbox3d_cam: np.ndarray        # (P, 8, 3)
    corners_px: np.ndarray        # (P, 8, 2), NaN where not given
    depths_m: np.ndarray          # (P, 8), NaN where not given
    entry: np.ndarray             # (P,) index of the image entry in the file
    instance: np.ndarray          # (P,) index in that entry's instances
    entry_image_ids: np.ndarray   # (E,) every entry's image_id, images without instances included


def is_omni3d_file(path: Path) -> bool:
    """A `.pth`, or a JSON document whose top level is a list (JSON lines start with an object)."""
    path = Path(path)
    if path.suffix in TORCH_SUFFIXES:
        return True
    try:
        with path.open("rb") as fh:
            head = fh.read(4096).lstrip()
    except OSError:
        return False
    return head.startswith(b"[")


def _plain(obj):
    """Tensors and numpy values -> Python lists and numbers, so one checker serves .json and .pth."""
    if hasattr(obj, "tolist") and not isinstance(obj, (list, tuple, dict)):
        return obj.tolist()
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    return obj


def _torch_load(path: Path):
    import torch
    import torch.serialization as ser

    try:
        needed = ser.get_unsafe_globals_in_checkpoint(str(path))
    except Exception as exc:   # any unreadable archive is a problem of the user's file
        raise MocaError(f"{path}: not a torch-saved file ({type(exc).__name__}); expected a list saved with "
                        f"torch.save") from None
    foreign = [g for g in needed if g not in _NUMPY_GLOBALS and not g.startswith("numpy.dtypes.")]
    if foreign:
        raise MocaError(f"{path}: holds objects of type {foreign[0]}, which are not loaded (only lists, dicts, "
                        f"numbers, tensors and numpy arrays are); save plain lists or arrays")
    allowed = []
    for name in needed:
        module, _, attr = name.rpartition(".")
        try:
            allowed.append(getattr(__import__(module, fromlist=[attr]), attr))
        except (ImportError, AttributeError):
            raise MocaError(f"{path}: needs {name}, which this numpy does not have") from None
    if allowed:
        # an array's dtype is rebuilt through its numpy.dtypes class, which the scan above does not list
        allowed += [t for t in vars(np.dtypes).values() if isinstance(t, type) and issubclass(t, np.dtype)]
    import pickle

    try:
        with ser.safe_globals(allowed):
            return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).split("WeightsUnpickler error:")[-1].strip().splitlines()[0]
        raise MocaError(f"{path}: cannot be loaded with weights_only=True ({first}); save plain lists, tensors "
                        f"or numpy arrays") from None


def load_omni3d_file(path: str | Path) -> list:
    path = Path(path)
    if not path.is_file():
        raise MocaError(f"{path}: predictions file not found")
    if path.suffix in TORCH_SUFFIXES:
        data = _plain(_torch_load(path))
    else:
        try:
            data = loads_json(read_bytes(path, "predictions file"), allow_nan=False)
        except JSONError as exc:
            raise MocaError(f"{path}: not valid JSON ({exc.msg}{exc.where}); NaN and Infinity are not "
                            f"allowed") from None
    if not isinstance(data, list):
        raise MocaError(f"{path}: expected a list with one entry per image (the Omni3D evaluator's format), "
                        f"got {type(data).__name__}")
    return data


def _numbers(value, shape: tuple, at: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or arr.shape != shape or isinstance(value, (str, bytes)):
        raise MocaError(f"{at}: expected {' × '.join(map(str, shape))} numbers")
    if not np.isfinite(arr).all():
        raise MocaError(f"{at}: contains NaN or infinity")
    return arr


def _integer(value, at: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not float(value).is_integer():
        raise MocaError(f"{at}: expected an integer, got {value!r}")
    return int(value)


def _instance(inst, path: Path, e: int, j: int, image_id: int, bbox_xywh: bool) -> tuple:
    rec = f"entry {e} (image_id {image_id}) instance {j}"
    if not isinstance(inst, dict):
        raise MocaError(f"{where(path, rec)}: expected an object with bbox and bbox3D")
    for key in ("bbox", "bbox3D"):
        if key not in inst:
            raise MocaError(f"{where(path, rec, key)}: missing")
    if "image_id" in inst and _integer(inst["image_id"], where(path, rec, "image_id")) != image_id:
        raise MocaError(f"{where(path, rec, 'image_id')}: {inst['image_id']} differs from its entry's {image_id}")
    box = _numbers(inst["bbox"], (4,), where(path, rec, "bbox"))
    if bbox_xywh:
        box = np.array([box[0], box[1], box[0] + box[2], box[1] + box[3]])
    if box[2] <= box[0] or box[3] <= box[1]:
        raise MocaError(f"{where(path, rec, 'bbox')}: x2 ≤ x1 or y2 ≤ y1 (expected "
                        + ("x, y, w, h" if bbox_xywh else "x1, y1, x2, y2") + " in pixels)")
    box3d = _numbers(inst["bbox3D"], (8, 3), where(path, rec, "bbox3D"))
    if (box3d[:, 2] <= 0).any():
        raise MocaError(f"{where(path, rec, 'bbox3D')}: a corner has z ≤ 0 (behind the camera); it cannot be projected")
    corners = np.full((8, 2), np.nan)
    depths = np.full(8, np.nan)
    if ("corners_px" in inst) != ("depths_m" in inst):
        raise MocaError(f"{where(path, rec)}: corners_px and depths_m go together")
    if "corners_px" in inst:
        corners = _numbers(inst["corners_px"], (8, 2), where(path, rec, "corners_px"))
        depths = _numbers(inst["depths_m"], (8,), where(path, rec, "depths_m"))
        if (depths <= 0).any():
            raise MocaError(f"{where(path, rec, 'depths_m')}: depths must be > 0 metres")
    category = _integer(inst["category_id"], where(path, rec, "category_id")) if "category_id" in inst else -1
    score = inst.get("score", 1.0)
    if isinstance(score, bool) or not isinstance(score, (int, float)) or not math.isfinite(score):
        raise MocaError(f"{where(path, rec, 'score')}: expected a finite number, got {score!r}")
    return box, category, float(score), box3d, corners, depths


def read_omni3d_predictions(path: str | Path, bbox_xywh: bool = False) -> Omni3DPredictions:
    """Parse and check every entry; an image_id given by two entries is an error."""
    path = Path(path)
    data = load_omni3d_file(path)
    cols: dict[str, list] = {k: [] for k in ("image_id", "box", "category", "score", "box3d", "corners", "depths",
                                            "entry", "instance")}
    entry_ids, first = [], {}
    for e, entry in enumerate(data):
        if not isinstance(entry, dict) or "image_id" not in entry:
            raise MocaError(f"{where(path, f'entry {e}')}: expected an object with image_id and instances")
        image_id = _integer(entry["image_id"], where(path, f"entry {e}", "image_id"))
        if image_id in first:
            raise MocaError(f"{where(path, f'entry {e}', 'image_id')}: {image_id} already given by entry "
                            f"{first[image_id]}; give one entry per image")
        first[image_id] = e
        entry_ids.append(image_id)
        instances = entry.get("instances", [])
        if not isinstance(instances, list):
            raise MocaError(f"{where(path, f'entry {e}', 'instances')}: expected a list")
        for j, inst in enumerate(instances):
            values = (image_id, *_instance(inst, path, e, j, image_id, bbox_xywh), e, j)
            for key, v in zip(cols, values, strict=True):
                cols[key].append(v)
    if not entry_ids:
        raise MocaError(f"{path}: no image entries (empty list)")

    def arr(key, shape, dtype=np.float64):
        return np.array(cols[key], dtype=dtype).reshape((-1, *shape))

    return Omni3DPredictions(path, arr("image_id", (), np.int64), arr("box", (4,)), arr("category", (), np.int64),
                             arr("score", ()), arr("box3d", (8, 3)), arr("corners", (8, 2)), arr("depths", (8,)),
                             arr("entry", (), np.int64), arr("instance", (), np.int64),
                             np.array(entry_ids, dtype=np.int64))


def match_to_ground_truth(preds: Omni3DPredictions, gt_image_id: np.ndarray, gt_box_px: np.ndarray,
                          gt_category: np.ndarray, match_iou: float, match_category: bool) -> np.ndarray:
    """For each of the M ground-truth rows, the index of its predicted instance, or -1 (a miss).

    Per image, Hungarian matching maximising the summed 2D IoU between predicted `bbox` and GT
    tight boxes (both in original pixels); a pair below `match_iou` is no match. With
    `match_category`, pairs of different categories have IoU 0.
    """
    match = np.full(len(gt_image_id), -1, dtype=np.int64)
    by_image: dict[int, list[int]] = {}
    for p, image_id in enumerate(preds.image_id.tolist()):
        by_image.setdefault(image_id, []).append(p)
    for image_id in np.unique(gt_image_id):
        gt_rows = np.flatnonzero(gt_image_id == image_id)
        pred_rows = np.array(by_image.get(int(image_id), []), dtype=np.int64)
        if not pred_rows.size:
            continue
        iou = box2d_iou(gt_box_px[gt_rows], preds.bbox_px[pred_rows])
        if match_category:
            iou = np.where(gt_category[gt_rows, None] == preds.category_id[None, pred_rows], iou, 0.0)
        g, p = linear_sum_assignment(-iou)
        ok = iou[g, p] >= match_iou
        match[gt_rows[g[ok]]] = pred_rows[p[ok]]
    return match


def omni3d_records(image_id: np.ndarray, K: np.ndarray, width: np.ndarray, height: np.ndarray,
                   category_id: np.ndarray, bbox_px: np.ndarray, bbox3d_cam: np.ndarray,
                   corners_px: np.ndarray | None = None, depths_m: np.ndarray | None = None) -> list[dict]:
    """M instances -> the evaluator's list, one entry per image (first-seen order), score 1.

    `corners_px` / `depths_m` (the free corners a box was fitted to) are added when given.
    """
    entries: dict[int, dict] = {}
    for i, img in enumerate(np.asarray(image_id).tolist()):
        entry = entries.setdefault(img, {"image_id": img, "K": np.asarray(K[i], dtype=float).tolist(),
                                         "width": int(width[i]), "height": int(height[i]), "instances": []})
        inst = {"image_id": img, "category_id": int(category_id[i]),
                "bbox": np.asarray(bbox_px[i], dtype=float).tolist(), "score": 1.0,
                "depth": float(np.mean(bbox3d_cam[i][:, 2])), "bbox3D": np.asarray(bbox3d_cam[i], dtype=float).tolist()}
        if corners_px is not None:
            inst["corners_px"] = np.asarray(corners_px[i], dtype=float).tolist()
            inst["depths_m"] = np.asarray(depths_m[i], dtype=float).tolist()
        entry["instances"].append(inst)
    return list(entries.values())


def split_index(prepared: Path, split: str) -> tuple[set[int], dict[int, int]]:
    """The image ids of `split` in the prepared artifact's annotation files (images whose annotations
    were all dropped included) and each kept annotation's category_id."""
    files = sorted((Path(prepared) / "annotations").glob(f"*_{split}.json"))
    images: set[int] = set()
    category: dict[int, int] = {}
    for f in files:
        data = parse_json(f)
        images.update(int(im["id"]) for im in data.get("images", []))
        category.update((int(a["id"]), int(a["category_id"])) for a in data.get("annotations", []))
    return images, category
