"""`moca3d eval`: score a checkpoint (on cached features) or another model's predictions file.

Every source is turned into the same thing (stages/eval/predicted.py) — 8 corners in the prepared
letterbox frame (the model's input_size px square, 512 in the paper) and a metric depth per corner for
every scored annotation, plus a box where the source predicts one — and
scored with `metrics.instance_metrics` against the prepared artifact's ground truth, next to a
trivial baseline for context:

  box_corners: the 8 corners on the 4 corners of the tight 2D box (the 4 lowest of the canonical
  order at the box's bottom-left/right corners, the 4 highest at its top ones, two each), all at
  depth Z = f_y · baseline_height_m / box height in pixels (an object `baseline_height_m` tall that
  fills the box). It uses only the box and K, nothing of the GT 3D box or depths; its corners are
  coplanar, so its IoU3D is 0 by construction.

Sources: a checkpoint on cached features (stages/eval/from_checkpoint.py, decoded by the post-processor
predict and serve use); a JSON-lines file (data/predictions.py, one line per annotation); an Omni3D
evaluator file (data/omni3d_predictions.py) or `predict`'s predictions.jsonl (stages/eval/from_predict.py,
turned into one), whose instances are matched to the ground truth by 2D IoU (stages/eval/from_files.py) —
GT left unmatched is counted per source as `n_missed` and the metrics are over the matched instances
(the paper's oracle-2D protocol). Boxes (`bbox3d_cam`, Omni3D
`bbox3D`, the Cube head) are scored as the boxes they are; free corners are rectified for IoU3D.
A MoCA3D-Cube checkpoint (one with `cube.` adapter weights) is scored twice: `model` is its
corners, rectified as any model's, and `cube` its parametric box.

Output (an artifact of kind "eval"): metrics.json, metrics.csv, predictions.h5, plots/, table.txt
and report.html (stages/eval/report.py), and with `export="omni3d"` predictions_omni3d.json.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...artifacts import check_made_from, input_ref, publish
from ...artifacts.writers import write_atomic, write_json
from ...baselines import BASELINES
from ...config.eval import EvalConfig
from ...console import log, print_table
from ...data.omni3d_predictions import (
    CATEGORY_META,
    category_meta,
    omni3d_records,
    split_index,
)
from ...data.samples import Samples, read_samples
from ...errors import MocaError
from ...geometry import from_letterbox_rows
from ...metrics import METRICS, NHD_THRESHOLDS, instance_metrics, project_letterboxed, summarize
from ...recipe_loader import to_dict
from . import report
from .ap import AP_FILE, ap_metrics, ap_table, omni3d_table
from .from_checkpoint import from_checkpoint
from .from_files import from_predictions
from .predicted import Predicted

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
class Scored:
    pred_uv_px512: np.ndarray
    pred_depth_m: np.ndarray
    values: dict


def _select(samples: Samples, cfg: EvalConfig, source: str) -> Samples:
    return samples.select(samples.of_sources(cfg.datasets, "eval.datasets", f"{source} (split '{cfg.split}')"))


def ground_truth(samples: Samples) -> dict:
    """The arrays `metrics.instance_metrics` scores a prediction against, by its keyword names."""
    return {"gt_uv_px512": report.gt_corners_px512(samples),
            "gt_depth_m": samples.depth_m.astype(np.float64),
            "K": samples.K.astype(np.float64),
            "letterbox": samples.letterbox.astype(np.float64),
            "gt_bbox3d_cam": samples.bbox3d_cam.astype(np.float64),
            "frame_px": samples.letterbox_px}


# A 1e300 corner overflows the cross products and norms on its way to a value the documented rule then drops
# (metrics.invalid_values): those steps are not errors, and their warnings were 12 lines of noise per run.
@np.errstate(over="ignore", invalid="ignore", divide="ignore")
def score(samples: Samples, pred: Predicted, cfg: EvalConfig, train: Samples | None = None) -> dict[str, Scored]:
    """The predictors of one run on the covered rows: model (+ cube) and the baselines (`train`: the prepared
    train split, the category-size prior's source)."""
    gt = ground_truth(samples)
    common = {"reference_yaw": cfg.rectify == "reference", "cuboid_tol_deg": cfg.cuboid_tol_deg}
    scored = {MODEL: Scored(pred.uv_letterbox_px, pred.depth_m,
                            instance_metrics(pred.uv_letterbox_px, pred.depth_m, **gt, pred_box_cam=pred.box_cam,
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
    corners_px = from_letterbox_rows(s.pred_uv_px512, samples.letterbox)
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
        pred, paths, source = from_predictions(samples, predictions, fmt, cfg, prepared, ap)
        inputs += [input_ref("predictions", p) for p in paths]   # after the checks: no sidecar for a bad file
        return pred, inputs, source
    check_made_from(Path(features), "features", prepared, "prepared")
    inputs += [input_ref("checkpoint", Path(checkpoint)), input_ref("features", Path(features), "features")]
    pred = from_checkpoint(samples, Path(checkpoint), Path(features), device=cfg.device, batch_size=cfg.batch_size,
                           num_workers=cfg.num_workers, nhead=nhead)
    return pred, inputs, {"kind": "checkpoint", "path": str(Path(checkpoint).resolve())}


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


def _evaluate(cfg: EvalConfig, prepared: Path, everything: Samples, pred: Predicted, source: dict, ap: bool):
    """Score the source on the rows it covers -> (those samples, the scored predictors, their summaries,
    metrics.json's content, the tables, the AP record or None)."""
    samples = everything.select(pred.rows)
    bad = int((~(np.isfinite(pred.uv_letterbox_px).all(axis=(1, 2)) & np.isfinite(pred.depth_m).all(axis=1))).sum())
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
    return samples, scored, summaries, metrics, tables, ap_record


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
    samples, scored, summaries, metrics, tables, ap_record = _evaluate(cfg, prepared, everything, pred, source, ap)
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
