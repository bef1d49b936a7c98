"""Omni3D evaluator predictions (what Cube R-CNN, OVMono3D and DetAny3D write): read, match, write.

A list with one entry per image, `{"image_id", "K", "width", "height", "instances": [{"image_id",
"category_id", "bbox", "score", "depth", "bbox3D": [[x, y, z] × 8] (metres, camera frame, Omni3D
vertex order), "center_cam", "center_2D", "dimensions", "pose"}]}`, as JSON or as a torch-saved
`.pth` (loaded with `weights_only=True`; numpy arrays inside are allowed, nothing else). As Cube
R-CNN's `instances_to_coco_json` writes it, `bbox` is x, y, w, h in pixels (XYWH_ABS; x1, y1, x2,
y2 for other writers with `bbox_xywh=False`) and `category_id` the model's contiguous index
0..N-1, named by the `thing_classes` of the `category_meta.json` Cube R-CNN keeps in its output
folder. Our own export adds `corners_px` [[u, v] × 8] and `depths_m` [d × 8] to each instance —
MoCA3D's free corners, which its PAG and NHD are computed on — and the reader uses them when
present; other keys are ignored.

A detection that cannot be scored (a non-finite number, a corner at z ≤ 0, an empty 2D box, a
box that is no cuboid) is dropped and counted by reason; a fault of the file's structure (not a
list, a missing key, a wrong shape, a repeated image) stops with a MocaError naming the file, the
entry and the field.

Detections are matched to the ground truth of their image as Omni3D's evaluator assigns them:
in descending score, each takes the unmatched GT box of highest 2D IoU ≥ the threshold
(metrics_ap.match), optionally only within a category.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..bounded import JSONError, loads_json, read_bytes
from ..errors import MocaError, where
from ..geometry import box3d_validity
from ..metrics_ap import Boxes, match
from .cubercnn_outputs import CATEGORY_META, DATASET_IDS

# eval and the documented examples (docs/eval.md, docs/eval_detector.py) import these from here.
from .cubercnn_outputs import category_meta as category_meta
from .cubercnn_outputs import find_category_meta as find_category_meta
from .cubercnn_outputs import meta_search_folders as meta_search_folders
from .cubercnn_outputs import predictions_files as predictions_files
from .cubercnn_outputs import read_category_meta as read_category_meta
from .omni3d_ground_truth import split_image_sources as split_image_sources
from .omni3d_ground_truth import split_index as split_index

TORCH_SUFFIXES = (".pth", ".pt")
# Globals a torch-saved file may need beyond torch's own: those numpy uses to pickle arrays and scalars.
_NUMPY_GLOBALS = ("numpy.core.multiarray._reconstruct", "numpy._core.multiarray._reconstruct", "numpy.ndarray",
                  "numpy.dtype", "numpy.core.multiarray.scalar", "numpy._core.multiarray.scalar")


# Why a detection is dropped, in the order the checks run: the keys of `n_invalid_detections`.
INVALID_REASONS = ("non_finite", "empty_bbox", "behind_camera", "not_cuboid")


@dataclass
class Omni3DPredictions:
    """P valid predicted instances, flattened over the images; `entry`/`instance` say where each came from."""

    path: Path
    image_id: np.ndarray          # (P,) int64
    bbox_px: np.ndarray           # (P, 4) x1, y1, x2, y2
    category_id: np.ndarray       # (P,) int64 as the file writes it, -1 where not given
    score: np.ndarray             # (P,)
    bbox3d_cam: np.ndarray        # (P, 8, 3)
    depth_m: np.ndarray           # (P,) the file's `depth` (Cube R-CNN: mean corner z), else the mean z
    corners_px: np.ndarray        # (P, 8, 2), NaN where not given
    depths_m: np.ndarray          # (P, 8), NaN where not given
    entry: np.ndarray             # (P,) index of the image entry in the file
    instance: np.ndarray          # (P,) index in that entry's instances
    entry_image_ids: np.ndarray   # (E,) every entry's image_id, images without instances included
    n_invalid: dict               # dropped detections per reason (INVALID_REASONS)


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
    """A numeric array of `shape` (non-finite values kept: the caller drops that detection)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = None
    if arr is None or isinstance(value, (str, bytes)) or arr.size != int(np.prod(shape)) or (
            arr.shape != shape and arr.ndim > 1):
        raise MocaError(f"{at}: expected {' × '.join(map(str, shape))} numbers")
    return arr.reshape(shape)


def _integer(value, at: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or not float(
            value).is_integer() or not -2 ** 63 <= int(value) < 2 ** 63:
        raise MocaError(f"{at}: expected an integer (64-bit), got {value!r}")
    return int(value)


def _instance(inst, path: Path, e: int, j: int, image_id: int, bbox_xywh: bool) -> tuple:
    """(box, category, score, depth, box3d, corners, depths, reason) of one instance; reason '' when valid."""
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
        with np.errstate(over="ignore", invalid="ignore"):      # an overflow is a non-finite box, dropped below
            box = np.array([box[0], box[1], box[0] + box[2], box[1] + box[3]])
    box3d = _numbers(inst["bbox3D"], (8, 3), where(path, rec, "bbox3D"))
    corners, depths = np.full((8, 2), np.nan), np.full(8, np.nan)
    if ("corners_px" in inst) != ("depths_m" in inst):
        raise MocaError(f"{where(path, rec)}: corners_px and depths_m go together")
    if "corners_px" in inst:
        corners = _numbers(inst["corners_px"], (8, 2), where(path, rec, "corners_px"))
        depths = _numbers(inst["depths_m"], (8,), where(path, rec, "depths_m"))
    category = _integer(inst["category_id"], where(path, rec, "category_id")) if "category_id" in inst else -1
    score = inst.get("score", 1.0)
    if isinstance(score, bool) or not isinstance(score, (int, float)):
        raise MocaError(f"{where(path, rec, 'score')}: expected a number, got {score!r}")
    depth = inst.get("depth", None)
    depth = float(np.mean(box3d[:, 2])) if depth is None else float(_numbers(depth, (1,), where(path, rec, "depth"))[0])
    finite = all(np.isfinite(v).all() for v in (box, box3d, corners if "corners_px" in inst else 0.0,
                                                 depths if "corners_px" in inst else 0.0, score, depth))
    reason = ("non_finite" if not finite else "empty_bbox" if box[2] <= box[0] or box[3] <= box[1]
              else "behind_camera" if (box3d[:, 2] <= 0).any() or ("corners_px" in inst and (depths <= 0).any())
              else "")
    return box, category, float(score), depth, box3d, corners, depths, reason


def _entry_instances(entry, path: Path, e: int) -> tuple[int, list]:
    if not isinstance(entry, dict) or "image_id" not in entry:
        raise MocaError(f"{where(path, f'entry {e}')}: expected an object with image_id and instances")
    image_id = _integer(entry["image_id"], where(path, f"entry {e}", "image_id"))
    if "K" in entry:                  # a list or an array, 3 × 3 or the 9 numbers in a row
        _numbers(entry["K"], (3, 3), where(path, f"entry {e}", "K"))
    instances = entry.get("instances", [])
    if not isinstance(instances, list):
        raise MocaError(f"{where(path, f'entry {e}', 'instances')}: expected a list")
    return image_id, instances


def read_omni3d_predictions(path: str | Path, bbox_xywh: bool = True, cuboid_tol_deg: float = 1.0,
                            data: list | None = None) -> Omni3DPredictions:
    """Parse and check every entry; an image_id given by two entries is an error; detections that
    cannot be scored are dropped and counted (module docstring). `data`: the entries when the caller
    made them from another format (eval's predict reader), else the file at `path` is loaded."""
    path = Path(path)
    data = load_omni3d_file(path) if data is None else data
    keys = ("image_id", "box", "category", "score", "depth", "box3d", "corners", "depths", "entry", "instance")
    cols: dict[str, list] = {k: [] for k in keys}
    n_invalid = dict.fromkeys(INVALID_REASONS, 0)
    entry_ids, first = [], {}
    for e, entry in enumerate(data):
        image_id, instances = _entry_instances(entry, path, e)
        if image_id in first:
            raise MocaError(f"{where(path, f'entry {e}', 'image_id')}: {image_id} already given by entry "
                            f"{first[image_id]}; give one entry per image")
        first[image_id] = e
        entry_ids.append(image_id)
        for j, inst in enumerate(instances):
            *values, reason = _instance(inst, path, e, j, image_id, bbox_xywh)
            if reason:
                n_invalid[reason] += 1
                continue
            for key, v in zip(keys, (image_id, *values, e, j), strict=True):
                cols[key].append(v)
    if not entry_ids:
        raise MocaError(f"{path}: no image entries (empty list)")

    def arr(key, shape, dtype=np.float64):
        return np.array(cols[key], dtype=dtype).reshape((-1, *shape))

    box3d = arr("box3d", (8, 3))
    cuboid = box3d_validity(box3d, right_angle_tol_deg=cuboid_tol_deg)[0] if len(box3d) else np.zeros(0, bool)
    n_invalid["not_cuboid"] = int((~cuboid).sum())
    out = Omni3DPredictions(path, arr("image_id", (), np.int64), arr("box", (4,)), arr("category", (), np.int64),
                            arr("score", ()), box3d, arr("depth", ()), arr("corners", (8, 2)), arr("depths", (8,)),
                            arr("entry", (), np.int64), arr("instance", (), np.int64),
                            np.array(entry_ids, dtype=np.int64), n_invalid)
    return select(out, np.flatnonzero(cuboid))


def select(preds: Omni3DPredictions, rows: np.ndarray) -> Omni3DPredictions:
    """The predictions of `rows` (the per-file fields unchanged)."""
    fields = {k: (v[rows] if isinstance(v, np.ndarray) and k != "entry_image_ids" else v)
              for k, v in vars(preds).items()}
    return Omni3DPredictions(**fields)


def match_to_ground_truth(preds: Omni3DPredictions, gt_image_id: np.ndarray, gt_box_px: np.ndarray,
                          gt_category: np.ndarray, match_iou: float, match_category: bool,
                          min_score: float) -> np.ndarray:
    """For each of the M ground-truth rows, the index of its predicted instance, or -1 (a miss).

    Per image, detections scoring ≥ `min_score` in descending score each take the unmatched GT
    tight box of highest 2D IoU ≥ `match_iou` (both boxes in original pixels), as Omni3D's
    evaluator assigns; with `match_category` only a GT of the detection's (mapped) category.
    """
    keep = np.flatnonzero(preds.score >= min_score)
    n_gt = len(gt_image_id)
    gt_cat = np.asarray(gt_category, np.int64) if match_category else np.zeros(n_gt, np.int64)
    det_cat = preds.category_id[keep] if match_category else np.zeros(keep.size, np.int64)
    gt = Boxes(np.asarray(gt_image_id, np.int64), gt_cat, np.asarray(gt_box_px, np.float64), None, np.zeros(n_gt),
               ignore=np.zeros(n_gt, bool))
    det = Boxes(preds.image_id[keep], det_cat, preds.bbox_px[keep], None, np.zeros(keep.size), score=preds.score[keep])
    m = match(gt, det, "2D", thresholds=np.array([match_iou]), ranges=[(-np.inf, np.inf)],
              max_dets=max(1, keep.size))
    det_gt = m.det_gt[0, 0]
    out = np.full(n_gt, -1, dtype=np.int64)
    hit = det_gt >= 0
    out[det_gt[hit]] = keep[hit]
    return out


def merge_predictions(parts: list[Omni3DPredictions]) -> Omni3DPredictions:
    """Several files' predictions (one per test set) as one: an image given by two files is an error."""
    if len(parts) == 1:
        return parts[0]
    seen: dict[int, Path] = {}
    for part in parts:
        for img in part.entry_image_ids.tolist():
            if img in seen:
                raise MocaError(f"{part.path}: image_id {img} is also given by {seen[img]}; each image belongs to "
                                f"one test set's file")
            seen[img] = part.path
    arrays = {k: np.concatenate([getattr(p, k) for p in parts]) for k, v in vars(parts[0]).items()
              if isinstance(v, np.ndarray)}
    n_invalid = {k: sum(p.n_invalid[k] for p in parts) for k in parts[0].n_invalid}
    return Omni3DPredictions(path=parts[0].path, n_invalid=n_invalid, **arrays)


def map_categories(preds: Omni3DPredictions, names: list[str] | None, gt_ids_by_name: dict[str, int],
                   meta: Path | None) -> np.ndarray:
    """Each detection's category as a GT category id: through the names of a category_meta.json
    (contiguous ids; a name the GT does not have gives -1), else the ids as written."""
    if names is None:
        return preds.category_id.copy()
    bad = np.flatnonzero(preds.category_id >= len(names))
    if bad.size:
        p = int(bad[0])
        raise MocaError(f"{where(preds.path, f'entry {preds.entry[p]} instance {preds.instance[p]}', 'category_id')}: "
                        f"{preds.category_id[p]} is not a contiguous id of the {len(names)} thing_classes of {meta}; "
                        f"pass the category_meta.json of the model that wrote the file (eval.omni3d_categories=FILE)")
    lookup = np.array([gt_ids_by_name.get(n, -1) for n in names] + [-1], dtype=np.int64)
    return lookup[preds.category_id]             # -1 (not given) reads the appended -1


def check_categories(preds: Omni3DPredictions, category: np.ndarray, gt_ids: set[int], meta: Path | None,
                     searched: list[Path] | None) -> None:
    """When categories matter (match_category, AP). `searched`: the folders a category_meta.json was
    looked for in and not found — the file's ids are then Cube R-CNN's contiguous ones with no names,
    which are never read as dataset ids (most of them are one, of another category). Without a search
    (eval.omni3d_categories=dataset_ids, predict's lines) the ids as written must be GT category ids."""
    if meta is not None:
        return
    if searched:
        raise MocaError(f"{preds.path}: its category_id are a model's contiguous ids (as Cube R-CNN writes them) "
                        f"and no {CATEGORY_META} names them in {', '.join(map(str, searched))}; pass it with "
                        f"eval.omni3d_categories=FILE (eval.omni3d_categories={DATASET_IDS} if the file writes the "
                        f"dataset's category ids)")
    bad = np.flatnonzero(~np.isin(category, np.array(sorted(gt_ids), dtype=np.int64)))
    if bad.size:
        p = int(bad[0])
        raise MocaError(f"{where(preds.path, f'entry {preds.entry[p]} instance {preds.instance[p]}', 'category_id')}: "
                        f"{category[p]} is no category id of the ground truth")


def omni3d_records(image_id: np.ndarray, K: np.ndarray, width: np.ndarray, height: np.ndarray,
                   category_id: np.ndarray, bbox_px: np.ndarray, bbox3d_cam: np.ndarray,
                   corners_px: np.ndarray | None = None, depths_m: np.ndarray | None = None) -> list[dict]:
    """M instances -> the evaluator's list as Cube R-CNN writes it, one entry per image (first-seen
    order), score 1: `bbox` x, y, w, h from x1, y1, x2, y2 `bbox_px`, `category_id` as given (the
    caller's contiguous ids), `depth` the mean corner z, and the box's `center_cam`, `center_2D`,
    `dimensions` (edge lengths v0→v1, v0→v3, v0→v4) and `pose` (object-to-camera rotation).

    `corners_px` / `depths_m` (the free corners a box was fitted to) are added when given.
    """
    import torch

    from ..geometry.camera import project
    from ..geometry.rotation import box_parameters

    box3d = np.asarray(bbox3d_cam, dtype=np.float64)
    centre, size, R = (t.numpy() for t in box_parameters(torch.from_numpy(box3d)))
    centre_2d = project(centre[:, None], np.asarray(K, dtype=np.float64))[:, 0]
    xyxy = np.asarray(bbox_px, dtype=np.float64)
    xywh = np.concatenate([xyxy[:, :2], xyxy[:, 2:] - xyxy[:, :2]], axis=1)
    entries: dict[int, dict] = {}
    for i, img in enumerate(np.asarray(image_id).tolist()):
        entry = entries.setdefault(img, {"image_id": img, "K": np.asarray(K[i], dtype=float).tolist(),
                                         "width": int(width[i]), "height": int(height[i]), "instances": []})
        inst = {"image_id": img, "category_id": int(category_id[i]), "bbox": xywh[i].tolist(), "score": 1.0,
                "depth": float(box3d[i][:, 2].mean()), "bbox3D": box3d[i].tolist(), "center_cam": centre[i].tolist(),
                "center_2D": centre_2d[i].tolist(), "dimensions": size[i].tolist(), "pose": R[i].tolist()}
        if corners_px is not None:
            inst["corners_px"] = np.asarray(corners_px[i], dtype=float).tolist()
            inst["depths_m"] = np.asarray(depths_m[i], dtype=float).tolist()
        entry["instances"].append(inst)
    return list(entries.values())
