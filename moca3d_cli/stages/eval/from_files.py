"""`moca3d eval --predictions FILE...`: another model's predictions, read and turned into the rows of the
evaluated samples they cover.

A JSON-lines file (data/predictions.py) has one line per annotation. An Omni3D evaluator file
(data/omni3d_predictions.py), or `predict`'s predictions.jsonl (stages/eval/from_predict.py, turned into
one), has detections, matched to the ground truth by 2D IoU (the paper's oracle-2D protocol): GT left
unmatched is counted as `n_missed`, detections left over as `n_extra`.

`cfg` is the `eval:` recipe section, as in stages/eval/ap.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...console import log
from ...data.omni3d_predictions import (
    DATASET_IDS,
    check_categories,
    find_category_meta,
    is_omni3d_file,
    map_categories,
    match_to_ground_truth,
    merge_predictions,
    meta_search_folders,
    predictions_files,
    read_category_meta,
    read_omni3d_predictions,
    split_image_sources,
    split_index,
)
from ...data.predictions import align_predictions, read_predictions
from ...data.samples import Samples
from ...errors import MocaError
from ...geometry import to_letterbox_rows
from ...metrics import project_letterboxed
from .from_predict import is_predict_file, predict_entries
from .predicted import Predicted


def from_predictions(samples: Samples, predictions, fmt: str, cfg, prepared: Path, ap: bool):
    """`predictions` (a file or folder, or a list of them) in format `fmt` (auto: detected) -> (Predicted,
    the files read, metrics.json's `source`)."""
    paths = predictions_files(predictions if isinstance(predictions, (list, tuple)) else [predictions])
    if fmt == "auto":
        found = {"omni3d" if is_omni3d_file(p) else "predict" if is_predict_file(p) else "jsonl" for p in paths}
        if len(found) > 1:
            raise MocaError(f"--predictions: {', '.join(map(str, paths))} are of different formats "
                            f"({', '.join(sorted(found))}); give files of one format")
        fmt = found.pop()
    if fmt == "jsonl" and len(paths) > 1:
        raise MocaError(f"--predictions: {paths[0]} and {len(paths) - 1} more: JSON lines are scored one file "
                        f"at a time (several files are Omni3D-format test sets)")
    if ap and fmt == "jsonl":
        raise MocaError(f"{paths[0]}: --ap scores detections; give a predictions file in the Omni3D "
                        f"evaluator's format (--format omni3d) or predict's output, not JSON lines")
    if fmt == "jsonl":
        pred = _from_jsonl(samples, paths[0], cfg)
    else:
        pred = _from_omni3d(samples, paths, cfg, prepared, ap, from_predict=fmt == "predict")
    return pred, paths, _predictions_source(predictions, paths, fmt)


def _from_jsonl(samples: Samples, path: Path, cfg) -> Predicted:
    preds = read_predictions(path)
    corners_px, depth_m, box_cam, is_box = align_predictions(preds, samples.ann_id, samples.K, cfg.split)
    return Predicted(np.arange(len(samples)), to_letterbox_rows(corners_px, samples.letterbox), depth_m, box_cam,
                     is_box)


def _omni3d_categories(preds, cfg, names_by_id: dict[int, str], needed: bool,
                       dataset_ids: bool = False) -> np.ndarray:
    """The detections' categories as GT category ids (contiguous ids through category_meta.json).
    `dataset_ids` (predict's lines, the detector's COCO ids): no category_meta.json is looked for."""
    search = not dataset_ids and cfg.omni3d_categories != DATASET_IDS
    meta = find_category_meta(preds.path, cfg.omni3d_categories, search=search)
    names = read_category_meta(meta) if meta is not None else None
    category = map_categories(preds, names, {n: i for i, n in names_by_id.items()}, meta)
    if needed:
        check_categories(preds, category, set(names_by_id), meta, meta_search_folders(preds.path) if search else None)
    return category, names


def _read_detections(paths: list[Path], cfg, prepared: Path, split_images: dict, names_by_id: dict,
                     needed: bool, from_predict: bool):
    """Every file's valid detections, checked against the split, categories mapped, merged (one file per
    test set, as Cube R-CNN writes them), and the model's category names (None without a category_meta.json)."""
    parts, model_names = [], None
    split_ids = np.array(sorted(split_images), dtype=np.int64)
    for path in paths:
        entries = predict_entries(path, split_images, cfg.split) if from_predict else None
        preds = read_omni3d_predictions(path, bbox_xywh=cfg.omni3d_bbox == "xywh" or from_predict,
                                        cuboid_tol_deg=cfg.cuboid_tol_deg, data=entries)
        foreign = np.flatnonzero(~np.isin(preds.entry_image_ids, split_ids))
        if foreign.size:
            e = int(foreign[0])
            raise MocaError(f"{path}: entry {e} field 'image_id': {preds.entry_image_ids[e]} is not an image of "
                            f"split '{cfg.split}' of {prepared} ({foreign.size} of the file's "
                            f"{preds.entry_image_ids.size} image ids are not); score it against the artifact and "
                            f"split it was predicted on")
        if sum(preds.n_invalid.values()):
            log(f"eval: {path}: dropped detections that cannot be scored: "
                + ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in preds.n_invalid.items() if n))
        preds.category_id, names = _omni3d_categories(preds, cfg, names_by_id, needed, from_predict)
        if names is not None:
            model_names = sorted(set(model_names or []) | set(names))
        parts.append(preds)
    return merge_predictions(parts), model_names


def _note_uncovered(samples: Samples, preds, prepared: Path, split: str) -> None:
    """Say so when whole sources have no image in the predictions (one file per test set given, not all)."""
    sources = split_image_sources(prepared, split)
    covered = {sources.get(int(i)) for i in preds.entry_image_ids.tolist()}
    missing = sorted(set(samples.dataset.tolist()) - covered)
    if missing and len(missing) < len(set(samples.dataset.tolist())):
        n = int(np.isin(samples.dataset, missing).sum())
        log(f"eval: the predictions have no image of {', '.join(missing)}: their {n} GT count as missed; give "
            f"their files too (--predictions DIR or FILE...) or score the others alone (eval.datasets=[...])")


def _from_omni3d(samples: Samples, paths: list[Path], cfg, prepared: Path, ap: bool,
                 from_predict: bool = False) -> Predicted:
    """Match the files' detections to the evaluated GT (module docstring); corners from `corners_px`
    where the file has them (our export), else the projection of `bbox3D`. `from_predict`: the file
    is predict's lines, turned into the evaluator's layout (bbox x, y, w, h) with the split's images."""
    split_images, category, names_by_id = split_index(prepared, cfg.split)
    preds, model_names = _read_detections(paths, cfg, prepared, split_images, names_by_id, cfg.match_category or ap,
                                          from_predict)
    _note_uncovered(samples, preds, prepared, cfg.split)
    gt_image_id = samples.image_id[samples.image_index]
    gt_category = np.array([category.get(int(a), -1) for a in samples.ann_id], dtype=np.int64)
    match = match_to_ground_truth(preds, gt_image_id, samples.box_px.astype(np.float64), gt_category,
                                  cfg.match_iou, cfg.match_category, cfg.min_score)
    rows = np.flatnonzero(match >= 0)
    if not rows.size:
        raise MocaError(f"{paths[0]}: none of its {preds.image_id.size} detections matches a ground-truth box of "
                        f"split '{cfg.split}' at 2D IoU ≥ {cfg.match_iou:g}; check the bbox format "
                        f"(eval.omni3d_bbox), the split and eval.min_score")
    sub = samples.select(rows)
    p = match[rows]
    box = preds.bbox3d_cam[p]
    uv, depth_m = project_letterboxed(box, sub.K.astype(np.float64), sub.letterbox.astype(np.float64))
    own = np.isfinite(preds.corners_px[p]).all(axis=(1, 2))
    uv[own] = to_letterbox_rows(preds.corners_px[p], sub.letterbox)[own]
    depth_m[own] = preds.depths_m[p][own]
    in_scope = np.isin(preds.image_id, gt_image_id) & (preds.score >= cfg.min_score)
    matching = {"match_iou": cfg.match_iou, "match_category": cfg.match_category, "min_score": cfg.min_score,
                "n_detections": int(preds.image_id.size + sum(preds.n_invalid.values())),
                "n_invalid_detections": dict(preds.n_invalid),
                "n_below_min_score": int((preds.score < cfg.min_score).sum()), "n_matched": int(rows.size),
                "n_extra": int(in_scope.sum() - rows.size), "n_missed": int(len(samples) - rows.size),
                "images_without_entry": int(np.setdiff1d(gt_image_id, preds.entry_image_ids).size)}
    return Predicted(rows, uv, depth_m, box, np.ones(rows.size, dtype=bool), matching=matching,
                     detections=preds, gt_category=gt_category, category_names=names_by_id,
                     model_categories=model_names)


def _predictions_source(given, paths: list[Path], fmt: str) -> dict:
    """metrics.json's `source`: `path` the one file or folder given (the run's name in compare), else
    the first file; `files` every file read."""
    given = list(given) if isinstance(given, (list, tuple)) else [given]
    main = Path(given[0]) if len(given) == 1 else paths[0]
    return {"kind": "predictions", "format": fmt, "path": str(main.resolve()),
            "files": [str(p.resolve()) for p in paths]}
