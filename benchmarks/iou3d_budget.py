"""Where a run's IoU3D is lost: the test split's IoU3D recomputed with one half of the prediction
replaced by the ground truth (the image corners or the depths), and the ground truth itself with
known errors added, so the depth accuracy a target IoU3D asks for can be read off.

    python benchmarks/iou3d_budget.py EVAL_DIR PREPARED_DIR [--split test] [--seed 0]

EVAL_DIR is a `moca3d eval` run (its predictions.h5, predictor "model"), PREPARED_DIR the prepared
artifact it scored. Depth errors are multiplicative: "per object" scales all 8 corner depths of a box
by one factor 1 ± e (the error a size-from-appearance depth makes: the box slides along its rays),
"per corner" each corner by its own 1 ± e (random signs); image noise is Gaussian per coordinate in
512-letterbox px. Every row is scored by the same `metrics.instance_metrics` as `moca3d eval`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import h5py
import numpy as np
from rich.table import Table

from moca3d_cli.console import print_table
from moca3d_cli.data.samples import read_samples
from moca3d_cli.metrics import instance_metrics, pooled
from moca3d_cli.stages.eval.evaluate import ground_truth

DEPTH_ERRORS = (0.05, 0.10, 0.20)
PIXEL_NOISE_PX512 = (5.0, 10.0)


def load(eval_dir: Path, prepared: Path, split: str):
    """The scored rows' ground truth and the model's predictions, aligned by annotation id."""
    samples = read_samples(prepared, split)
    with h5py.File(eval_dir / "predictions.h5", "r") as f:
        ann_id = f["ann_id"][:]
        pred_uv, pred_depth = f["model/pred_corners_px512"][:], f["model/pred_depth_m"][:]
    row = {a: i for i, a in enumerate(samples.ann_id.tolist())}
    gt = ground_truth(samples.select([row[a] for a in ann_id.tolist()]))
    return gt, pred_uv.astype(np.float64), pred_depth.astype(np.float64)


def variants(gt: dict, pred_uv: np.ndarray, pred_depth: np.ndarray, rng: np.random.Generator):
    """(name, image corners px512, depths m) per row of the table."""
    uv, depth = gt["gt_uv_px512"], gt["gt_depth_m"]
    yield "model (as scored)", pred_uv, pred_depth
    yield "model uv, GT depth", pred_uv, depth
    yield "GT uv, model depth", uv, pred_depth
    yield "GT uv, GT depth", uv, depth
    n = len(depth)
    for e in DEPTH_ERRORS:
        sign = rng.choice([-1.0, 1.0], size=(n, 1))
        yield f"GT uv, depth x(1±{e:.0%}) per box", uv, depth * (1 + e * sign)
    for e in DEPTH_ERRORS:
        sign = rng.choice([-1.0, 1.0], size=(n, 8))
        yield f"GT uv, depth x(1±{e:.0%}) per corner", uv, depth * (1 + e * sign)
    for s in PIXEL_NOISE_PX512:
        yield f"GT uv + {s:.0f} px noise, GT depth", uv + rng.normal(0, s, uv.shape), depth


def main(argv: list[str] | None = None) -> list[tuple[str, dict]]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("eval_dir", type=Path)
    ap.add_argument("prepared", type=Path)
    ap.add_argument("--split", default="test")
    ap.add_argument("--seed", type=int, default=0, help="the error signs and the pixel noise")
    args = ap.parse_args(argv)
    gt, pred_uv, pred_depth = load(args.eval_dir, args.prepared, args.split)
    rows = [(name, pooled(instance_metrics(uv, depth, **gt)))
            for name, uv, depth in variants(gt, pred_uv, pred_depth, np.random.default_rng(args.seed))]
    table = Table(title=f"IoU3D budget: {args.eval_dir}, {len(pred_uv)} {args.split} instances")
    for col in ("corners (uv) / depths", "PAG_uv px512", "PAG_d %", "IoU3D", "IoU3D = 0"):
        table.add_column(col, justify="left" if col == "corners (uv) / depths" else "right")
    for name, p in rows:
        table.add_row(name, f"{p['pag_uv_px512']:.2f}", f"{p['pag_d_pct']:.1f}", f"{p['iou3d']:.3f}",
                      f"{p['iou3d_zero_frac']:.0%}")
    print_table(table)
    return rows


if __name__ == "__main__":
    main()
