"""`moca3d eval`: score a checkpoint (on cached features) or another model's predictions file.

Every source is turned into the same thing — 8 corners in the 512 letterbox frame and a metric
depth per corner for every scored annotation, plus a box where the source predicts one — and
scored with `metrics.instance_metrics` against the prepared artifact's ground truth, next to a
trivial baseline for context:

  box_corners: the 8 corners on the 4 corners of the tight 2D box (the 4 lowest of the canonical
  order at the box's bottom-left/right corners, the 4 highest at its top ones, two each), all at
  depth Z = f_y · baseline_height_m / box height in pixels (an object `baseline_height_m` tall that
  fills the box). It uses only the box and K, nothing of the GT 3D box or depths; its corners are
  coplanar, so its IoU3D is 0 by construction.

Sources: a checkpoint on cached features; a JSON-lines file (data/predictions.py, one line per
annotation); an Omni3D evaluator file (data/omni3d_predictions.py) or `predict`'s predictions.jsonl
(stages/eval/from_predict.py, turned into one), whose instances are matched to
the ground truth by 2D IoU — GT left unmatched is counted per source as `n_missed` and the metrics
are over the matched instances (the paper's oracle-2D protocol). Boxes (`bbox3d_cam`, Omni3D
`bbox3D`, the Cube head) are scored as the boxes they are; free corners are rectified for IoU3D.
A MoCA3D-Cube checkpoint (one with `cube.` adapter weights) is scored twice: `model` is its
corners, rectified as any model's, and `cube` its parametric box.

Output (an artifact of kind "eval"): metrics.json, metrics.csv, predictions.h5, plots/, table.txt
and report.html (stages/eval/report.py), and with `export="omni3d"` predictions_omni3d.json.
Under torchrun every rank runs the model on its own rows (rank::world, no padding) and rank 0
gathers, so each instance is counted once.
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...artifacts import check_made_from, input_ref, publish
from ...artifacts.writers import write_atomic, write_json
from ...baselines import BASELINES
from ...config.eval import EvalConfig
from ...console import log, print_table, progress_bar
from ...data.omni3d_predictions import (
    CATEGORY_META,
    DATASET_IDS,
    category_meta,
    check_categories,
    find_category_meta,
    is_omni3d_file,
    map_categories,
    match_to_ground_truth,
    merge_predictions,
    meta_search_folders,
    omni3d_records,
    predictions_files,
    read_category_meta,
    read_omni3d_predictions,
    split_image_sources,
    split_index,
)
from ...data.predictions import align_predictions, read_predictions
from ...data.samples import Samples, read_samples
from ...errors import MocaError
from ...metrics import METRICS, NHD_THRESHOLDS, instance_metrics, project_letterboxed, summarize
from ...recipe_loader import to_dict
from . import report
from .ap import AP_FILE, ap_metrics, ap_table, omni3d_table
from .from_predict import is_predict_file, predict_entries

BASELINE = "box_corners"
CUBE = "cube"
MODEL = "model"
BASELINE_DEFINITION = ("the 8 corners on the tight 2D box's corners (bottom 4 at its bottom-left/right, top 4 at "
                       "its top-left/right, two each), all at depth f_y * {h:g} m / box height in pixels")
# Every baseline of baselines.BASELINES, defined for metrics.json ({h}: eval.baseline_height_m).
BASELINE_DEFINITIONS = {
    BASELINE: BASELINE_DEFINITION,
    "category_size": ("the box_corners corners at depth f_y * H / box height in pixels, H the mean height of the "
                      "annotation's category over the prepared train split (all its rows' mean for a category it "
                      "lacks; {h:g} m where no categories are recorded)"),
}
EXPORT_FILE = "predictions_omni3d.json"


@dataclass
class Predicted:
    """A source's predictions for the rows of the evaluated samples it covers."""

    rows: np.ndarray                      # (M,) indices into the evaluated samples
    uv_px512: np.ndarray                  # (M, 8, 2)
    depth_m: np.ndarray                   # (M, 8)
    box_cam: np.ndarray | None = None     # (M, 8, 3) on the is_box rows (NaN elsewhere)
    is_box: np.ndarray | None = None      # (M,)
    cube_box_cam: np.ndarray | None = None  # MoCA3D-Cube's own box, scored as predictor `cube`
    matching: dict | None = None          # Omni3D format: how the detections matched
    detections: object | None = None      # Omni3D format: the valid detections (for --ap)
    gt_category: np.ndarray | None = None  # Omni3D format: every evaluated sample's GT category id
    category_names: dict | None = None    # Omni3D format: GT category names by id
    model_categories: list | None = None  # Omni3D format: the model's thing_classes (category_meta.json)


@dataclass
class Scored:
    pred_uv_px512: np.ndarray
    pred_depth_m: np.ndarray
    values: dict


def _select(samples: Samples, cfg: EvalConfig, source: str) -> Samples:
    if not cfg.datasets:
        return samples
    present = sorted(set(samples.dataset.tolist()))
    unknown = [d for d in cfg.datasets if d not in present]
    if unknown:
        raise MocaError(f"{source}: eval.datasets names '{unknown[0]}', which has no samples in split "
                        f"'{cfg.split}' (present: {', '.join(present)})")
    return samples.select(np.isin(samples.dataset, cfg.datasets))


def ground_truth(samples: Samples) -> dict:
    """The arrays `metrics.instance_metrics` scores a prediction against, by its keyword names."""
    return {"gt_uv_px512": report.gt_corners_px512(samples),
            "gt_depth_m": samples.depth_m.astype(np.float64),
            "K": samples.K.astype(np.float64),
            "letterbox": samples.letterbox.astype(np.float64),
            "gt_bbox3d_cam": samples.bbox3d_cam.astype(np.float64),
            "frame_px": samples.letterbox_px}


def _to_px512(samples: Samples, corners_px: np.ndarray) -> np.ndarray:
    lb = samples.letterbox.astype(np.float64)
    return corners_px * lb[:, None, 0:1] + lb[:, None, 1:3]


def _from_jsonl(samples: Samples, path: Path, cfg: EvalConfig) -> Predicted:
    preds = read_predictions(path)
    corners_px, depth_m, box_cam, is_box = align_predictions(preds, samples.ann_id, samples.K, cfg.split)
    return Predicted(np.arange(len(samples)), _to_px512(samples, corners_px), depth_m, box_cam, is_box)


def _omni3d_categories(preds, cfg: EvalConfig, names_by_id: dict[int, str], needed: bool,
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


def _read_detections(paths: list[Path], cfg: EvalConfig, prepared: Path, split_images: dict, names_by_id: dict,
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


def _from_omni3d(samples: Samples, paths: list[Path], cfg: EvalConfig, prepared: Path, ap: bool,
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
    uv_px512, depth_m = project_letterboxed(box, sub.K.astype(np.float64), sub.letterbox.astype(np.float64))
    own = np.isfinite(preds.corners_px[p]).all(axis=(1, 2))
    uv_px512[own] = _to_px512(sub, preds.corners_px[p])[own]
    depth_m[own] = preds.depths_m[p][own]
    in_scope = np.isin(preds.image_id, gt_image_id) & (preds.score >= cfg.min_score)
    matching = {"match_iou": cfg.match_iou, "match_category": cfg.match_category, "min_score": cfg.min_score,
                "n_detections": int(preds.image_id.size + sum(preds.n_invalid.values())),
                "n_invalid_detections": dict(preds.n_invalid),
                "n_below_min_score": int((preds.score < cfg.min_score).sum()), "n_matched": int(rows.size),
                "n_extra": int(in_scope.sum() - rows.size), "n_missed": int(len(samples) - rows.size),
                "images_without_entry": int(np.setdiff1d(gt_image_id, preds.entry_image_ids).size)}
    return Predicted(rows, uv_px512, depth_m, box, np.ones(rows.size, dtype=bool), matching=matching,
                     detections=preds, gt_category=gt_category, category_names=names_by_id,
                     model_categories=model_names)


def _from_checkpoint(samples: Samples, checkpoint: Path, features: Path, cfg: EvalConfig,
                     nhead: int | None) -> Predicted | None:
    uv, depth, boxes, rows = _run_model(samples, checkpoint, features, cfg, nhead)
    if uv is None:
        return None
    return Predicted(rows, uv, depth, cube_box_cam=boxes)


def _run_model(samples: Samples, checkpoint: Path, features: Path, cfg: EvalConfig, nhead: int | None):
    """Model corners (M, 8, 2) px512, depths (M, 8) m and, for a MoCA3D-Cube checkpoint, its boxes
    (M, 8, 3) camera frame (else None), on rank 0 (None elsewhere), and the rows that were scored
    (images without features are skipped)."""
    import torch
    import torch.distributed as dist
    from torch.utils.data import DataLoader, Subset

    from ...data.dataset import FeatureSamples, check_features_fit
    from ...data.features import FeatureReader
    from ...distributed import init_distributed, shutdown_distributed
    from ...inference import run_batch
    from ...model import has_cube_head, load_cube_model, load_model

    reader = FeatureReader(features)
    cube = has_cube_head(checkpoint)
    arch = {} if nhead is None else {"nhead": nhead}
    model = load_cube_model(checkpoint, **arch) if cube else load_model(checkpoint, **arch)
    check_features_fit(samples, reader, model.config.input_size, model.config.feature_channels,
                       prepared="the prepared artifact", features=features, network=str(checkpoint),
                       channels_hint="use the features it was trained on")
    rows = np.flatnonzero(reader.valid[samples.image_index])
    if not rows.size:
        raise MocaError(f"{features}: none of the {len(samples)} annotations to evaluate has features "
                        f"(their images failed in cache-features); nothing to score")
    d, device = init_distributed(cfg.device)
    try:
        if rows.size < len(samples) and d.is_main:
            log(f"eval: {len(samples) - rows.size} annotations skipped: their images have no features in {features}")
        mine = rows[d.rank::d.world_size]
        model = model.to(device)
        loader = DataLoader(Subset(FeatureSamples(samples, reader), mine.tolist()), batch_size=cfg.batch_size,
                            shuffle=False, num_workers=cfg.num_workers)
        uv, depth, boxes = [], [], []
        bar_ctx = progress_bar(len(mine), "eval", "samples") if d.is_main else nullcontext()
        with torch.inference_mode(), bar_ctx as bar:
            for batch in loader:
                out = run_batch(model, batch, device)
                uv.append(out["corners_px512"])
                depth.append(out["depth_m"])
                if cube:
                    boxes.append(out["box_cam_m"])
                if bar is not None:
                    bar.advance(len(batch["row"]))
        uv = np.concatenate(uv) if uv else np.zeros((0, 8, 2))
        depth = np.concatenate(depth) if depth else np.zeros((0, 8))
        boxes = np.concatenate(boxes) if boxes else np.zeros((0, 8, 3))
        if d.enabled:
            gathered = [None] * d.world_size
            dist.all_gather_object(gathered, (mine, uv, depth, boxes))
            if not d.is_main:
                return None, None, None, rows
            mine = np.concatenate([g[0] for g in gathered])
            uv = np.concatenate([g[1] for g in gathered])
            depth = np.concatenate([g[2] for g in gathered])
            boxes = np.concatenate([g[3] for g in gathered])
    finally:
        shutdown_distributed(d)
    order = np.argsort(mine)                      # back to the rows' order: deterministic output
    return uv[order], depth[order], boxes[order] if cube else None, rows


# A 1e300 corner overflows the cross products and norms on its way to a value the documented rule then drops
# (metrics.invalid_values): those steps are not errors, and their warnings were 12 lines of noise per run.
@np.errstate(over="ignore", invalid="ignore", divide="ignore")
def score(samples: Samples, pred: Predicted, cfg: EvalConfig, train: Samples | None = None) -> dict[str, Scored]:
    """The predictors of one run on the covered rows: model (+ cube) and the baselines (`train`: the prepared
    train split, the category-size prior's source)."""
    gt = ground_truth(samples)
    common = {"reference_yaw": cfg.rectify == "reference", "cuboid_tol_deg": cfg.cuboid_tol_deg}
    scored = {MODEL: Scored(pred.uv_px512, pred.depth_m,
                            instance_metrics(pred.uv_px512, pred.depth_m, **gt, pred_box_cam=pred.box_cam,
                                             is_box=pred.is_box, **common))}
    if pred.cube_box_cam is not None:
        uv, depth = project_letterboxed(pred.cube_box_cam, gt["K"], gt["letterbox"])
        scored[CUBE] = Scored(uv, depth, instance_metrics(uv, depth, **gt, pred_box_cam=pred.cube_box_cam, **common))
    for name, make in BASELINES.items():
        uv, depth = make(samples, train, cfg.baseline_height_m)
        scored[name] = Scored(uv, depth, instance_metrics(uv, depth, **gt, **common))
    return scored


def train_split(prepared: Path) -> Samples | None:
    """The prepared artifact's train rows (the category-size prior), or None where it has none."""
    try:
        return read_samples(prepared, split="train")
    except MocaError:
        return None


def _check_scorable(summaries: dict, what: str) -> None:
    """A source whose every instance is invalid has no number to report: that is a failed run, not nulls."""
    for predictor, summary in summaries.items():
        for name, block in summary["datasets"].items():
            dead = [k for k in METRICS if k != "iou3d" and block["n"] and block["n_invalid"][k] == block["n"]]
            if dead:
                raise MocaError(f"{what}: every one of the {block['n']} {name} instances of '{predictor}' has a "
                                f"non-finite or absurd {dead[0]} (a NaN model or broken predictions); nothing to "
                                f"score")


def export_omni3d(samples: Samples, scored: dict, prepared: Path, split: str) -> tuple[list[dict], dict]:
    """The run's box predictions as Cube R-CNN writes them (data/omni3d_predictions.py) and the
    category_meta.json that names their contiguous ids: the Cube head's box where there is one, else
    the model's (rectified or given) cuboid, with score 1, the GT category and tight box, and the free
    corners they came from (corners_px, depths_m) so that PAG and NHD read back equal."""
    s = scored[CUBE if CUBE in scored else MODEL]
    _, category, names_by_id = split_index(prepared, split)
    meta = category_meta(names_by_id)
    contiguous = {int(k): v for k, v in meta["thing_dataset_id_to_contiguous_id"].items()}
    lb = samples.letterbox.astype(np.float64)
    corners_px = (s.pred_uv_px512 - lb[:, None, 1:3]) / lb[:, None, 0:1]
    box = s.values["pred_cuboid_cam"]
    # A NaN prediction has no box to write (the evaluator's JSON has no NaN); it reads back as a miss.
    ok = np.flatnonzero(np.isfinite(box).all(axis=(1, 2)) & np.isfinite(corners_px).all(axis=(1, 2))
                        & np.isfinite(s.pred_depth_m).all(axis=1) & (box[..., 2] > 0).all(axis=1))
    if ok.size < len(samples):
        log(f"eval: {len(samples) - ok.size} instances have no finite box in front of the camera; not exported")
    image = samples.image_index[ok]
    ids = np.array([contiguous.get(category.get(int(a), -1), -1) for a in samples.ann_id[ok]], dtype=np.int64)
    return omni3d_records(samples.image_id[image], samples.K[ok], samples.width[image], samples.height[image], ids,
                          samples.box_px[ok], box[ok], corners_px[ok], s.pred_depth_m[ok]), meta


def _gather(cfg: EvalConfig, prepared: Path, samples: Samples, checkpoint, features, predictions, fmt: str,
            nhead: int | None, ap: bool = False):
    """Run or read the source: (Predicted or None off rank 0, the manifest inputs, the source record)."""
    inputs = [input_ref("prepared", prepared, "prepared")]
    if predictions is not None:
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
        inputs += [input_ref("predictions", p) for p in paths]   # after the checks: no sidecar for a bad file
        return pred, inputs, _predictions_source(predictions, paths, fmt)
    check_made_from(Path(features), "features", prepared, "prepared")
    inputs += [input_ref("checkpoint", Path(checkpoint)), input_ref("features", Path(features), "features")]
    return (_from_checkpoint(samples, Path(checkpoint), Path(features), cfg, nhead), inputs,
            {"kind": "checkpoint", "path": str(Path(checkpoint).resolve())})


def _predictions_source(given, paths: list[Path], fmt: str) -> dict:
    """metrics.json's `source`: `path` the one file or folder given (the run's name in compare), else
    the first file; `files` every file read."""
    given = list(given) if isinstance(given, (list, tuple)) else [given]
    main = Path(given[0]) if len(given) == 1 else paths[0]
    return {"kind": "predictions", "format": fmt, "path": str(main.resolve()),
            "files": [str(p.resolve()) for p in paths]}


def _check_args(cfg: EvalConfig, out: Path, checkpoint, features, predictions, fmt, export, overwrite,
                ap: bool = False) -> None:
    if (predictions is None) == (checkpoint is None and features is None):
        raise MocaError("eval: give --checkpoint CKPT --features DIR, or --predictions FILE (one of the two)")
    if predictions is None and (checkpoint is None or features is None):
        raise MocaError("eval: --checkpoint and --features go together (the model runs on cached features)")
    if fmt not in ("auto", "jsonl", "omni3d", "predict") or (fmt != "auto" and predictions is None):
        raise MocaError(f"eval: --format is auto, jsonl, omni3d or predict and goes with --predictions, got {fmt}")
    if export not in (None, "omni3d"):
        raise MocaError(f"eval: --export takes omni3d, got {export}")
    if cfg.baseline_height_m <= 0:
        raise MocaError(f"eval.baseline_height_m must be > 0, got {cfg.baseline_height_m}")
    if cfg.batch_size < 1 or cfg.num_workers < 0:
        raise MocaError(f"eval.batch_size must be ≥ 1 and eval.num_workers ≥ 0, "
                        f"got {cfg.batch_size} and {cfg.num_workers}")
    if ap and predictions is None:
        raise MocaError("eval: --ap scores detections: give --predictions FILE in the Omni3D evaluator's format "
                        "or predict's predictions.jsonl")
    if cfg.ap_min_height_frac >= cfg.ap_max_height_frac:       # each alone is checked at load (ranges.py)
        raise MocaError(f"eval.ap_min_height_frac must be below eval.ap_max_height_frac, got "
                        f"{cfg.ap_min_height_frac} and {cfg.ap_max_height_frac}")
    if not 0 < cfg.match_iou <= 1 or not 0 <= cfg.cuboid_tol_deg < 45:
        raise MocaError(f"eval.match_iou must be in (0, 1] and eval.cuboid_tol_deg in [0, 45), "
                        f"got {cfg.match_iou} and {cfg.cuboid_tol_deg}")
    if out.exists() and not overwrite and (out.is_file() or any(out.iterdir())):
        raise MocaError(f"{out}: already exists; choose another --out or pass --overwrite")


def model_name(path: str) -> str:
    """A run's row label in `compare`: the file name, with the training run's name for a checkpoint
    in runs/train/NAME/checkpoints/ (every run's best is best.safetensors), and Cube R-CNN's output
    folder's name for what it wrote under OUTPUT_DIR/inference/."""
    p = Path(path)
    names = [q.name for q in p.parents]
    if "inference" in [p.name, *names]:
        up = [p, *p.parents]
        return up[[q.name for q in up].index("inference") + 1].name or p.name
    return f"{p.parent.parent.name}/{p.name}" if p.parent.name == "checkpoints" and p.parent.parent.name else p.name


def _metrics_record(cfg: EvalConfig, source: dict, pred: Predicted, summaries: dict) -> dict:
    metrics = {"split": cfg.split, "source": source, "model_name": model_name(source["path"]), "rectify": cfg.rectify,
               **summaries[MODEL],
               "baseline": {"name": BASELINE, "definition": BASELINE_DEFINITION.format(h=cfg.baseline_height_m),
                            **summaries[BASELINE]},
               "baselines": {name: {"definition": BASELINE_DEFINITIONS[name].format(h=cfg.baseline_height_m),
                                    **summaries[name]} for name in BASELINES},
               "nhd_thresholds": list(NHD_THRESHOLDS)}
    if pred.matching is not None:
        metrics["matching"] = pred.matching
    if CUBE in summaries:
        metrics[CUBE] = {"definition": "MoCA3D-Cube's parametric box: NHD on its corners, IoU3D on the box itself "
                                       "(no rectification), PAG on its projection", **summaries[CUBE]}
    return metrics


def _tables(cfg: EvalConfig, source: dict, summaries: dict) -> list:
    tables = [report.table(f"moca3d eval — {source['kind']} {Path(source['path']).name}, split {cfg.split}",
                           summaries[MODEL]),
              report.table(f"baseline {BASELINE} (box corners, depth from a {cfg.baseline_height_m:g} m object)",
                           summaries[BASELINE]),
              report.table("baseline category_size (box corners, depth from the category's mean train height)",
                           summaries["category_size"])]
    if CUBE in summaries:
        tables.insert(1, report.table("MoCA3D-Cube parametric box (the model's corners, rectified, are the table "
                                      "above)", summaries[CUBE]))
    return tables


def run_eval(cfg: EvalConfig, prepared: Path, out: Path, *, checkpoint: Path | None = None,
             features: Path | None = None, predictions: Path | list[Path] | None = None, format: str = "auto",
             export: str | None = None, overwrite: bool = False, nhead: int | None = None,
             ap: bool = False) -> dict | None:
    """Evaluate into the artifact `out`; returns metrics.json's content (None on ranks other than 0).

    Give `checkpoint` and `features`, or `predictions` (JSON lines, data/predictions.py, or the
    Omni3D evaluator's format, data/omni3d_predictions.py; `format` auto-detects): a file, or several
    files and folders of Omni3D-format test sets (Cube R-CNN's inference/<iter>/), merged. `export="omni3d"`
    also writes the predictions in the Omni3D evaluator's format; `ap` (Omni3D-format predictions)
    adds Omni3D's AP2D/AP3D (stages/eval/ap.py) as ap.json. `checkpoint` may be a Hub id; `nhead`
    is the head count of a checkpoint that records no config (`model.nhead=N` on the command line).
    """
    from ...hub import resolve_checkpoint

    prepared, out = Path(prepared), Path(out)
    predictions = None if predictions is None or (isinstance(predictions, (list, tuple)) and not predictions) \
        else predictions
    checkpoint = None if checkpoint is None else resolve_checkpoint(checkpoint)
    _check_args(cfg, out, checkpoint, features, predictions, format, export, overwrite, ap)
    everything = _select(read_samples(prepared, split=cfg.split), cfg, str(prepared))
    pred, inputs, source = _gather(cfg, prepared, everything, checkpoint, features, predictions, format, nhead, ap)
    if pred is None:
        return None
    samples = everything.select(pred.rows)
    bad = int((~(np.isfinite(pred.uv_px512).all(axis=(1, 2)) & np.isfinite(pred.depth_m).all(axis=1))).sum())
    if bad:
        log(f"eval: {bad} instances have non-finite predicted corners or depths; they are counted in n_invalid")
    scored = score(samples, pred, cfg, train_split(prepared))
    summaries = {name: summarize(s.values, samples.dataset, everything.dataset) for name, s in scored.items()}
    _check_scorable(summaries, source["path"])
    metrics = _metrics_record(cfg, source, pred, summaries)
    tables = _tables(cfg, source, summaries)
    ap_record = ap_metrics(everything, pred, cfg, prepared) if ap else None
    if ap_record is not None:
        tables += [ap_table(ap_record), omni3d_table(ap_record)]
    title = f"moca3d eval — {metrics['model_name']}, split {cfg.split}"
    with publish(out, "eval", to_dict(cfg), inputs, overwrite=overwrite) as pub:
        write_json(pub.path / "metrics.json", report.json_safe(metrics), indent=2, allow_nan=False)
        if ap_record is not None:
            write_json(pub.path / AP_FILE, report.json_safe(ap_record), indent=2, allow_nan=False)
        report.write_csv(pub.path / "metrics.csv", summaries)
        report.write_h5(pub.path / "predictions.h5", samples, scored)
        report.plots(pub.path / "plots", scored, summaries)
        write_atomic(pub.path / "table.txt", report.render(tables))
        report.write_report(pub.path / "report.html", title, samples, scored, summaries, pub.path / "plots", MODEL)
        if export == "omni3d":
            records, meta = export_omni3d(samples, scored, prepared, cfg.split)
            write_json(pub.path / EXPORT_FILE, records, indent=None, allow_nan=False)
            write_json(pub.path / CATEGORY_META, meta, indent=2)
        total = summaries[MODEL]["total"]
        pub.stats = report.json_safe({"n": total["n"], "n_missed": total["n_missed"], **{k: total[k] for k in METRICS},
                                      "datasets": {k: v["n"] for k, v in summaries[MODEL]["datasets"].items()}})
    for t in tables:
        print_table(t)
    log(f"eval: wrote {out}")
    return report.json_safe(metrics)
