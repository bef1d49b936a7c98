"""Throughput of the evaluation metrics on synthetic prediction / ground-truth pairs, and of AP.

    python benchmarks/eval.py [--instances 50000] [--detections-per-gt 10] [--seed 0] [--no-ap] [--numpy]

GT: gravity-aligned boxes (yaw only, 0.3-5 m, 4-40 m away) seen by six Omni3D-like cameras, in
the 512 letterbox frame. Predictions: the GT corners with 3 px noise in the 512 frame and 5 %
depth noise, in canonical order. First what a fresh process pays once, on its own line: numba's
import and the compiled kernels (geometry.kernels) loaded from their cache, or compiled where the
cache is cold (the line says which; `NUMBA_CACHE_DIR=$(mktemp -d)` forces a cold one). Then the
whole call of `metrics.instance_metrics` (all metrics, IoU3D included), each stage on its own, the
whole call again (warm) and pooling per dataset, in wall-clock and process CPU seconds. Target: all
metrics + pooling for 50,000 instances <= 3 s, printed steady-state and end to end in a fresh
process. `--numpy` runs the numpy paths only (geometry.compiled's threshold lifted), the figures
before the compiled kernels.

AP (metrics_ap, Omni3D's AP2D and AP3D): the same GT, 5 per image in 10 categories, and per GT
`--detections-per-gt` detections as a detector writes them — boxes around the object with centre,
size and yaw noise of varied size, 80 % of them of its category, random scores — so 50,000 GT give
500,000 detections. Target: AP3D (assignment at 10 thresholds x 4 depth ranges, accumulation,
summary) <= 60 s.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from moca3d_cli.config.model import paper_config
from moca3d_cli.geometry import (
    box3d_overlap,
    box3d_validity,
    compiled,
    letterbox_arrays,
    linear_assignment,
    project,
    rectify_cuboid,
)
from moca3d_cli.geometry.cuboid import TEMPLATE_SIGNS, pairwise_distances
from moca3d_cli.metrics import instance_metrics, summarize, unproject_letterboxed

CAMERAS = ((1242, 375, 721.5), (1600, 900, 1266.4), (640, 480, 518.9), (730, 530, 529.5), (480, 640, 590.0),
           (1440, 1920, 1708.0))
SOURCES = ("KITTI", "nuScenes", "SUNRGBD", "Hypersim", "ARKitScenes", "Objectron")


def synthetic(n: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    cam = rng.integers(len(CAMERAS), size=n)
    w, h, f = np.array(CAMERAS, dtype=np.float64)[cam].T
    K = np.zeros((n, 3, 3))
    K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = f, f, w / 2, h / 2, 1.0
    yaw = rng.uniform(-np.pi, np.pi, n)
    rot = np.zeros((n, 3, 3))
    rot[:, 0, 0], rot[:, 0, 2], rot[:, 1, 1], rot[:, 2, 0], rot[:, 2, 2] = (np.cos(yaw), np.sin(yaw), 1, -np.sin(yaw),
                                                                           np.cos(yaw))
    dims = rng.uniform(0.3, 5.0, (n, 3))
    z = rng.uniform(4.0, 40.0, n)
    centre = np.stack([rng.uniform(-0.3, 0.3, n) * z, rng.uniform(-0.1, 0.2, n) * z, z], axis=1)
    box = np.einsum("nij,nkj->nki", rot, 0.5 * TEMPLATE_SIGNS[None] * dims[:, None]) + centre[:, None]
    scale, _, _, pad_left, pad_top = letterbox_arrays(w, h, paper_config().input_size)
    letterbox = np.stack([scale, pad_left, pad_top, np.zeros(n)], axis=1)
    gt_uv = project(box, K) * scale[:, None, None] + letterbox[:, None, 1:3]
    gt_depth = box[..., 2]
    return {"pred_uv_px512": gt_uv + rng.normal(0, 3.0, gt_uv.shape),
            "pred_depth_m": gt_depth * (1 + rng.normal(0, 0.05, gt_depth.shape)),
            "gt_uv_px512": gt_uv, "gt_depth_m": gt_depth, "K": K, "letterbox": letterbox, "gt_bbox3d_cam": box,
            "dataset": np.array(SOURCES)[cam]}


def detections(d: dict, per_gt: int, seed: int, n_categories: int = 10, per_image: int = 5):
    """(GT Boxes, detection Boxes) for both AP modes from the synthetic GT (module docstring)."""
    from moca3d_cli import metrics_ap

    rng = np.random.default_rng(seed + 1)
    box = d["gt_bbox3d_cam"]
    n = box.shape[0]
    image = np.arange(n) // per_image
    category = rng.integers(n_categories, size=n)
    gt_uv = project(box, d["K"])
    gt2d = np.concatenate([gt_uv.min(axis=1), gt_uv.max(axis=1)], axis=1)
    src = np.repeat(np.arange(n), per_gt)
    quality = rng.uniform(0, 1, src.size)[:, None, None]
    centre = box[src].mean(axis=1, keepdims=True)
    size = np.linalg.norm(box[src] - centre, axis=2).mean(axis=1)[:, None, None]
    yaw = rng.normal(0, 0.3, src.size) * quality[:, 0, 0]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    local = box[src] - centre
    turned = np.stack([c * local[..., 0] + s * local[..., 2], local[..., 1], -s * local[..., 0] + c * local[..., 2]],
                      axis=-1)
    shift = rng.normal(0, 1, (src.size, 1, 3)) * quality * size
    det3d = centre + turned * rng.uniform(0.7, 1.3, (src.size, 1, 1)) + shift
    det_uv = project(det3d, d["K"][src])
    det2d = np.concatenate([det_uv.min(axis=1), det_uv.max(axis=1)], axis=1)
    det_cat = np.where(rng.random(src.size) < 0.8, category[src], rng.integers(n_categories, size=src.size))
    score = rng.random(src.size)
    gt_area = (gt2d[:, 2] - gt2d[:, 0]) * (gt2d[:, 3] - gt2d[:, 1])
    det_area = (det2d[:, 2] - det2d[:, 0]) * (det2d[:, 3] - det2d[:, 1])
    ignore = np.zeros(n, dtype=bool)
    return {mode: (metrics_ap.Boxes(image, category, gt2d, box, gt_range, ignore=ignore),
                   metrics_ap.Boxes(image[src], det_cat, det2d, det3d, det_range, score=score))
            for mode, gt_range, det_range in (("2D", gt_area, det_area),
                                              ("3D", box[..., 2].mean(axis=1), det3d[..., 2].mean(axis=1)))}


def ap_rows(d: dict, per_gt: int, seed: int) -> list:
    from moca3d_cli import metrics_ap

    rows = []
    for mode, (gt, det) in detections(d, per_gt, seed).items():
        categories = np.unique(gt.category)

        def run(gt=gt, det=det, mode=mode, categories=categories):
            m = metrics_ap.match(gt, det, mode)
            return metrics_ap.summarize(metrics_ap.accumulate(gt, det, m, categories), mode)

        summary, wall, cpu = timed(run)
        rows.append((f"AP{mode} ({gt.image.size} GT, {det.image.size} det.)", wall, cpu, summary["AP"]))
    return rows


def load_kernels(n: int) -> str:
    """Import and compile (or load from numba's cache) the kernels a batch of n rows uses, each called
    once on one row of the types iou3d and cuboid pass; what happened."""
    kernels = compiled.kernels(n)
    if kernels is None:
        return "none: numpy paths" + ("" if n < compiled.COMPILED_MIN_ROWS else " (no numba cache folder)")
    box = np.ascontiguousarray(TEMPLATE_SIGNS[None] * 0.5)
    kernels.validity_codes(box, 1e-3, 0.0)
    kernels.overlap_rows(box, box + 0.25, np.zeros(1, dtype=np.int64), np.zeros(1), np.zeros(1))
    kernels.linear_assignment(np.zeros((1, 8, 8)), np.empty((1, 8), dtype=np.int64))
    stats = [f.stats for f in (kernels.validity_codes, kernels.overlap_rows, kernels.linear_assignment)]
    if not kernels.CACHED:
        return "kernels compiled, no cache folder"
    return "kernels compiled" if any(s.cache_misses for s in stats) else "kernels from cache"


def timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def stage_rows(d: dict) -> list:
    """(name, wall s, CPU s) of each stage of instance_metrics on its own."""
    points = unproject_letterboxed(d["pred_uv_px512"], d["pred_depth_m"], d["K"], d["letterbox"])
    cuboid = rectify_cuboid(points)
    stages = [
        ("PAG_uv + PAG_d (2D Hungarian)",
         lambda: linear_assignment(pairwise_distances(d["gt_uv_px512"], d["pred_uv_px512"]))),
        ("NHD (unproject + 3D Hungarian)", lambda: linear_assignment(pairwise_distances(
            d["gt_bbox3d_cam"], unproject_letterboxed(d["pred_uv_px512"], d["pred_depth_m"], d["K"], d["letterbox"])))),
        ("rectification (PCA order + Kabsch)", lambda: rectify_cuboid(points)),
        ("IoU3D validity (both boxes)", lambda: (box3d_validity(cuboid), box3d_validity(d["gt_bbox3d_cam"]))),
        ("IoU3D exact overlap", lambda: box3d_overlap(cuboid, d["gt_bbox3d_cam"])),
    ]
    return [(name, *timed(fn)[1:]) for name, fn in stages]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instances", type=int, default=50000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--detections-per-gt", type=int, default=10)
    ap.add_argument("--no-ap", action="store_true", help="time the per-instance metrics only")
    ap.add_argument("--numpy", action="store_true", help="numpy paths only, no compiled kernels")
    args = ap.parse_args()
    if args.numpy:
        compiled.COMPILED_MIN_ROWS = 1 << 62
    n = args.instances
    d = synthetic(n, args.seed)
    inputs = {k: v for k, v in d.items() if k != "dataset"}
    note, once_wall, once_cpu = timed(lambda: load_kernels(n))
    _, first_wall, first_cpu = timed(lambda: instance_metrics(**inputs))

    rows = [("all metrics, first call", first_wall, first_cpu)] + stage_rows(d)
    values, wall, cpu = timed(lambda: instance_metrics(**inputs))
    rows.append(("all metrics, warm", wall, cpu))
    _, pool_wall, pool_cpu = timed(lambda: summarize(values, d["dataset"]))
    rows.append(("pooling per dataset + total", pool_wall, pool_cpu))

    print(f"{n} synthetic instances (6 sources), float64, one process, "
          f"{'numpy paths only' if args.numpy else 'compiled kernels'}")
    print(f"{'stage':52s} {'wall s':>8s} {'cpu s':>8s} {'inst/s wall':>12s} {'inst/s cpu':>12s}")
    print(f"{'once per process: ' + note:52s} {once_wall:8.2f} {once_cpu:8.2f}")
    for name, wall, cpu in rows:
        print(f"{name:52s} {wall:8.2f} {cpu:8.2f} {n / max(wall, 1e-9):12,.0f} {n / max(cpu, 1e-9):12,.0f}")
    # On a shared machine wall time includes waiting for a core; CPU time is what the work costs.
    load = f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    for label, (_, wall, cpu), add in (("steady state", rows[-2], (0.0, 0.0)),
                                       ("end to end in a fresh process", rows[0], (once_wall, once_cpu))):
        wall, cpu = add[0] + (wall + pool_wall) * 50000 / n, add[1] + (cpu + pool_cpu) * 50000 / n
        print(f"target: all metrics + pooling for 50,000 instances <= 3 s ({label}): wall {wall:.2f} s, "
              f"CPU {cpu:.2f} s -> {'met' if min(wall, cpu) <= 3 else 'NOT met'} ({load})")
    print(f"sanity: mean PAG_uv {values['pag_uv_px512'].mean():.2f} px512, PAG_d {values['pag_d_pct'].mean():.2f} %, "
          f"NHD {values['nhd'].mean():.3f}, IoU3D {values['iou3d'].mean():.3f}, "
          f"invalid {(~values['iou3d_valid']).sum()}")
    if args.no_ap:
        return
    for name, wall, cpu, value in ap_rows(d, args.detections_per_gt, args.seed):
        print(f"{name:38s} {wall:8.2f} {cpu:8.2f}   AP {100 * value:.2f} %")
        if name.startswith("AP3D"):
            print(f"target: AP3D over 50,000 GT and 500,000 detections <= 60 s: wall {wall:.2f} s, CPU {cpu:.2f} s "
                  f"-> {'met' if min(wall, cpu) <= 60 else 'NOT met'} (at this size, {load})")


if __name__ == "__main__":
    main()
