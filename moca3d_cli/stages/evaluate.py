"""`moca3d eval`: score a checkpoint (on cached features) or another model's predictions file.

Either source is turned into the same thing — 8 corners in the 512 letterbox frame and a metric
depth per corner for every evaluated annotation — and scored with `metrics.instance_metrics`
against the prepared artifact's ground truth, next to a trivial baseline for context:

  box_corners: the 8 corners on the 4 corners of the tight 2D box (the 4 lowest of the canonical
  order at the box's bottom-left/right corners, the 4 highest at its top ones, two each), all at
  depth Z = f_y · baseline_height_m / box height in pixels (an object `baseline_height_m` tall that
  fills the box). It uses only the box and K, nothing of the GT 3D box or depths; its corners are
  coplanar, so its IoU3D is 0 by construction.

A MoCA3D-Cube checkpoint (one with `cube.` adapter weights) is scored twice: `model` is its
corners, rectified as any model's, and `cube` its parametric box (NHD on the box's corners, IoU3D
on the box itself, PAG on its projection).

Output (an artifact of kind "eval"): metrics.json (per dataset and pooled, model and baseline),
metrics.csv, predictions.h5 (per instance), plots/, table.txt (what was printed).
Under torchrun every rank runs the model on its own rows (rank::world, no padding) and rank 0
gathers, so each instance is counted once.
"""

from __future__ import annotations

import csv
import io
import json
import math
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import h5py
import numpy as np

from ..artifacts import check_made_from, input_ref, publish
from ..config import to_dict
from ..console import log, print_table, progress_bar
from ..data.predictions import align_predictions, read_predictions
from ..data.samples import Samples, read_samples
from ..errors import MocaError
from ..geometry.letterbox import LETTERBOX_SIZE
from ..metrics import METRICS, NHD_THRESHOLDS, instance_metrics, nhd_threshold_key, project_letterboxed, summarize

BASELINE = "box_corners"
CUBE = "cube"
BASELINE_DEFINITION = ("the 8 corners on the tight 2D box's corners (bottom 4 at its bottom-left/right, top 4 at "
                       "its top-left/right, two each), all at depth f_y * {h:g} m / box height in pixels")
# Per-instance arrays written to predictions.h5 besides the metrics themselves.
_INSTANCE_ARRAYS = ("match_uv", "match_3d", "pred_points_cam", "pred_cuboid_cam", "iou3d_valid")


@dataclass
class EvalConfig:
    """The `eval:` recipe section."""

    split: str = "test"
    datasets: list[str] = field(default_factory=list)   # sources to score; empty = all in the split
    batch_size: int = 64
    device: str = "auto"
    num_workers: int = 0
    # reference: the published rectification, bug included (the PCA order inference mirrors the
    # yaw, see geometry/cuboid.py); corrected: it uses the principal axes themselves.
    rectify: Literal["reference", "corrected"] = "reference"
    baseline_height_m: float = 1.0


@dataclass
class _Scored:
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


def _ground_truth(samples: Samples) -> dict:
    return {"gt_uv_px512": samples.corners_norm.astype(np.float64) * LETTERBOX_SIZE,
            "gt_depth_m": samples.depth_m.astype(np.float64),
            "K": samples.K.astype(np.float64),
            "letterbox": samples.letterbox.astype(np.float64),
            "gt_bbox3d_cam": samples.bbox3d_cam.astype(np.float64)}


def box_corner_baseline(samples: Samples, height_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The box_corners baseline (module docstring): corners (M, 8, 2) px512 and depths (M, 8) m."""
    x1, y1, x2, y2 = (samples.box_norm.astype(np.float64) * LETTERBOX_SIZE).T
    bottom = [(x1, y2), (x1, y2), (x2, y2), (x2, y2)]
    top = [(x1, y1), (x1, y1), (x2, y1), (x2, y1)]
    uv = np.stack([np.stack(p, axis=-1) for p in bottom + top], axis=1)
    box_h_px = np.maximum((y2 - y1) / samples.letterbox[:, 0].astype(np.float64), 1e-6)
    depth = samples.K[:, 1, 1].astype(np.float64) * height_m / box_h_px
    return uv, np.repeat(depth[:, None], 8, axis=1)


def _from_predictions(samples: Samples, path: Path, split: str) -> tuple[np.ndarray, np.ndarray]:
    corners_px, depth_m = align_predictions(read_predictions(path), samples.ann_id, samples.K, split)
    lb = samples.letterbox.astype(np.float64)
    return corners_px * lb[:, None, 0:1] + lb[:, None, 1:3], depth_m


def _run_model(samples: Samples, checkpoint: Path, features: Path, cfg: EvalConfig):
    """Model corners (M, 8, 2) px512, depths (M, 8) m and, for a MoCA3D-Cube checkpoint, its boxes
    (M, 8, 3) camera frame (else None), on rank 0 (None elsewhere), and the rows that were scored
    (images without features are skipped)."""
    import torch
    import torch.distributed as dist
    from torch.utils.data import DataLoader, Subset

    from ..data.dataset import FeatureSamples
    from ..data.features import FeatureReader
    from ..model import has_cube_head, load_cube_model, load_model
    from ..training import init_distributed, shutdown_distributed

    reader = FeatureReader(features)
    if len(reader) != samples.num_images:
        raise MocaError(f"{features}: has {len(reader)} feature maps, the prepared artifact has "
                        f"{samples.num_images} images; rerun `moca3d cache-features`")
    cube = has_cube_head(checkpoint)
    model = load_cube_model(checkpoint) if cube else load_model(checkpoint)
    if reader.shape[1] != model.config.feature_channels:
        raise MocaError(f"{checkpoint}: the model takes {model.config.feature_channels}-channel features, "
                        f"{features} has {reader.shape[1]}; use the features it was trained on")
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
        inputs = ("features", "box_norm", "padding_mask") + (("K", "letterbox", "virtual_per_m") if cube else ())
        bar_ctx = progress_bar(len(mine), "eval", "samples") if d.is_main else nullcontext()
        with torch.inference_mode(), bar_ctx as bar:
            for batch in loader:
                out = model(*[batch[k].to(device) for k in inputs])
                uv.append(out["corners_px"].double().cpu().numpy())
                if cube:
                    boxes.append(out["cube_corners_m"].double().cpu().numpy())
                depth.append((out["depths_virtual"].double().cpu() / batch["virtual_per_m"].double()[:, None]).numpy())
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


def _score(samples: Samples, uv_px512: np.ndarray, depth_m: np.ndarray, cfg: EvalConfig) -> _Scored:
    values = instance_metrics(uv_px512, depth_m, **_ground_truth(samples), reference_yaw=cfg.rectify == "reference")
    return _Scored(uv_px512, depth_m, values)


def _score_box(samples: Samples, box_cam: np.ndarray, cfg: EvalConfig) -> _Scored:
    gt = _ground_truth(samples)
    uv, depth = project_letterboxed(box_cam, gt["K"], gt["letterbox"])
    values = instance_metrics(uv, depth, **gt, reference_yaw=cfg.rectify == "reference", pred_box_cam=box_cam)
    return _Scored(uv, depth, values)


def _table(title: str, summary: dict):
    from rich.table import Table

    table = Table(title=title)
    heads = [("n", "n"), ("pag_uv_px512", "PAG_uv\npx512"), ("pag_uv_px", "PAG_uv\npx"), ("pag_d_pct", "PAG_d\n%"),
             ("depth_abs_m", "|Δz|\nm"), ("nhd", "NHD"), (nhd_threshold_key(0.1), "NHD\n≤0.1"), ("iou3d", "IoU3D")]
    table.add_column("dataset", no_wrap=True)
    for _, label in heads:
        table.add_column(label, justify="right")
    blocks = list(summary["datasets"].items()) + [("TOTAL", summary["total"])]
    for name, block in blocks:
        table.add_row(name, *[str(block[k]) if k == "n" else f"{block[k]:.4g}" for k, _ in heads],
                      style="bold" if name == "TOTAL" else None)
    return table


def _render(tables) -> str:
    from rich.console import Console

    buf = io.StringIO()
    con = Console(file=buf, width=150, color_system=None, highlight=False)
    for t in tables:
        con.print(t)
    return buf.getvalue()


def _json_safe(obj):
    """NaN (a source whose every value was non-finite) as null: metrics.json stays strict JSON."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_json_safe(v) for v in obj]
    return None if isinstance(obj, float) and not math.isfinite(obj) else obj


def _csv_rows(summaries: dict) -> tuple[list[str], list[dict]]:
    rows = []
    for predictor, summary in summaries.items():
        for name, block in list(summary["datasets"].items()) + [("TOTAL", summary["total"])]:
            rows.append({"predictor": predictor, "dataset": name, **block})
    keys = list(rows[0].keys())
    return keys, rows


def _write_h5(path: Path, samples: Samples, scored: dict[str, _Scored]) -> None:
    gt = _ground_truth(samples)
    with h5py.File(path, "w") as f:
        f.create_dataset("ann_id", data=samples.ann_id)
        f.create_dataset("dataset", data=samples.dataset.astype(object), dtype=h5py.string_dtype("utf-8"))
        f.create_dataset("gt_corners_px512", data=gt["gt_uv_px512"])
        f.create_dataset("gt_depth_m", data=gt["gt_depth_m"])
        f.create_dataset("gt_bbox3d_cam", data=gt["gt_bbox3d_cam"])
        for name, s in scored.items():
            g = f.create_group(name)
            g.create_dataset("pred_corners_px512", data=s.pred_uv_px512)
            g.create_dataset("pred_depth_m", data=s.pred_depth_m)
            for key in METRICS + _INSTANCE_ARRAYS:
                g.create_dataset(key, data=s.values[key])
            g.create_dataset("iou3d_invalid_reason", data=s.values["iou3d_invalid_reason"].astype(object),
                             dtype=h5py.string_dtype("utf-8"))


def _plots(directory: Path, scored: dict[str, _Scored], summaries: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory.mkdir()
    shown = [("pag_uv_px512", "PAG_uv (512-letterbox px)"), ("pag_d_pct", "PAG_d (%)"),
             ("nhd", "NHD"), ("iou3d", "IoU3D")]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for ax, (key, label) in zip(axes.ravel(), shown, strict=True):
        values = {name: s.values[key][np.isfinite(s.values[key])] for name, s in scored.items()}
        # one range for all predictors (the 99th percentile of the largest), so the bars compare
        hi = 1.0 if key == "iou3d" else max([np.percentile(v, 99) for v in values.values() if v.size] + [1e-9])
        for name, v in values.items():
            ax.hist(np.clip(v, 0, hi), bins=50, range=(0, hi), alpha=0.6, label=name)
        ax.set_xlabel(label)
        ax.set_ylabel("instances")
        ax.legend()
    fig.tight_layout()
    fig.savefig(directory / "error_histograms.png", dpi=100)
    plt.close(fig)

    names = list(summaries["model"]["datasets"]) + ["TOTAL"]
    fig, axes = plt.subplots(1, 4, figsize=(16, 4))
    width = 0.8 / len(summaries)
    for ax, (key, label) in zip(axes, shown, strict=True):
        for i, (pred, summary) in enumerate(summaries.items()):
            blocks = [summary["datasets"][n] if n != "TOTAL" else summary["total"] for n in names]
            ax.bar(np.arange(len(names)) + i * width, [b[key] for b in blocks], width, label=pred)
        ax.set_xticks(np.arange(len(names)) + width * (len(summaries) - 1) / 2, names, rotation=30, ha="right")
        ax.set_title(label)
        ax.legend()
    fig.tight_layout()
    fig.savefig(directory / "per_dataset.png", dpi=100)
    plt.close(fig)


def run_eval(cfg: EvalConfig, prepared: Path, out: Path, checkpoint: Path | None = None,
             features: Path | None = None, predictions: Path | None = None, overwrite: bool = False) -> dict | None:
    """Evaluate into the artifact `out`; returns metrics.json's content (None on ranks other than 0).

    Give `checkpoint` and `features`, or `predictions` (a JSON-lines file, data/predictions.py).
    """
    prepared, out = Path(prepared), Path(out)
    if (predictions is None) == (checkpoint is None and features is None):
        raise MocaError("eval: give --checkpoint CKPT --features DIR, or --predictions FILE (one of the two)")
    if predictions is None and (checkpoint is None or features is None):
        raise MocaError("eval: --checkpoint and --features go together (the model runs on cached features)")
    if cfg.baseline_height_m <= 0:
        raise MocaError(f"eval.baseline_height_m must be > 0, got {cfg.baseline_height_m}")
    if cfg.batch_size < 1 or cfg.num_workers < 0:
        raise MocaError(f"eval.batch_size must be ≥ 1 and eval.num_workers ≥ 0, "
                        f"got {cfg.batch_size} and {cfg.num_workers}")
    if out.exists() and not overwrite and (out.is_file() or any(out.iterdir())):
        raise MocaError(f"{out}: already exists; choose another --out or pass --overwrite")

    inputs = [input_ref("prepared", prepared, "prepared")]
    samples = _select(read_samples(prepared, split=cfg.split), cfg, str(prepared))
    boxes = None
    if predictions is not None:
        uv, depth = _from_predictions(samples, Path(predictions), cfg.split)
        inputs.append(input_ref("predictions", Path(predictions)))   # after the checks: no sidecar for a bad file
        source = {"kind": "predictions", "path": str(Path(predictions).resolve())}
    else:
        check_made_from(Path(features), "features", prepared, "prepared")
        inputs += [input_ref("checkpoint", Path(checkpoint)), input_ref("features", Path(features), "features")]
        uv, depth, boxes, rows = _run_model(samples, Path(checkpoint), Path(features), cfg)
        if uv is None:
            return None
        samples = samples.select(rows)
        source = {"kind": "checkpoint", "path": str(Path(checkpoint).resolve())}
    if not np.isfinite(uv).all() or not np.isfinite(depth).all():
        bad = int((~(np.isfinite(uv).all(axis=(1, 2)) & np.isfinite(depth).all(axis=1))).sum())
        log(f"eval: {bad} instances have non-finite predicted corners or depths; they are left out of the means")

    scored = {"model": _score(samples, uv, depth, cfg)}
    if boxes is not None:
        scored[CUBE] = _score_box(samples, boxes, cfg)
    scored[BASELINE] = _score(samples, *box_corner_baseline(samples, cfg.baseline_height_m), cfg)
    summaries = {name: summarize(s.values, samples.dataset) for name, s in scored.items()}
    metrics = {"split": cfg.split, "source": source, "rectify": cfg.rectify,
               **summaries["model"],
               "baseline": {"name": BASELINE, "definition": BASELINE_DEFINITION.format(h=cfg.baseline_height_m),
                            **summaries[BASELINE]},
               "nhd_thresholds": list(NHD_THRESHOLDS)}
    if CUBE in summaries:
        metrics[CUBE] = {"definition": "MoCA3D-Cube's parametric box: NHD on its corners, IoU3D on the box itself "
                                       "(no rectification), PAG on its projection", **summaries[CUBE]}

    tables = [_table(f"moca3d eval — {source['kind']} {Path(source['path']).name}, split {cfg.split}",
                     summaries["model"]),
              _table(f"baseline {BASELINE} (box corners, depth from a {cfg.baseline_height_m:g} m object)",
                     summaries[BASELINE])]
    if CUBE in summaries:
        tables.insert(1, _table("MoCA3D-Cube parametric box (the model's corners, rectified, are the table above)",
                                summaries[CUBE]))
    with publish(out, "eval", to_dict(cfg), inputs, overwrite=overwrite) as pub:
        (pub.path / "metrics.json").write_text(json.dumps(_json_safe(metrics), indent=2) + "\n")
        keys, rows = _csv_rows(summaries)
        with open(pub.path / "metrics.csv", "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=keys)
            writer.writeheader()
            writer.writerows(rows)
        _write_h5(pub.path / "predictions.h5", samples, scored)
        _plots(pub.path / "plots", scored, summaries)
        (pub.path / "table.txt").write_text(_render(tables))
        total = summaries["model"]["total"]
        pub.stats = {"n": total["n"], **{k: total[k] for k in METRICS},
                     "datasets": {k: v["n"] for k, v in summaries["model"]["datasets"].items()}}
    for t in tables:
        print_table(t)
    log(f"eval: wrote {out}")
    return _json_safe(metrics)
