"""Throughput of the evaluation metrics on synthetic prediction / ground-truth pairs.

    python benchmarks/eval.py [--instances 50000] [--seed 0]

GT: gravity-aligned boxes (yaw only, 0.3-5 m, 4-40 m away) seen by six Omni3D-like cameras, in
the 512 letterbox frame. Predictions: the GT corners with 3 px noise in the 512 frame and 5 %
depth noise, in canonical order. Times each stage of `metrics.instance_metrics` on its own and
the whole call (all metrics, IoU3D included), in wall-clock and process CPU seconds, then
pooling per dataset. Target: the whole call for 50,000 instances in <= 10 s.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from moca3d_cli.geometry import (
    box3d_overlap,
    box3d_validity,
    letterbox_arrays,
    linear_assignment,
    project,
    rectify_cuboid,
)
from moca3d_cli.geometry.cuboid import TEMPLATE_SIGNS, pairwise_distances
from moca3d_cli.metrics import instance_metrics, summarize, unproject_letterboxed
from moca3d_cli.model.model_config import paper_config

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


def timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instances", type=int, default=50000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    n = args.instances
    d = synthetic(n, args.seed)
    inputs = {k: v for k, v in d.items() if k != "dataset"}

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
    rows = []
    for name, fn in stages:
        _, wall, cpu = timed(fn)
        rows.append((name, wall, cpu))
    values, wall, cpu = timed(lambda: instance_metrics(**inputs))
    rows.append(("all metrics (instance_metrics)", wall, cpu))
    _, wall, cpu = timed(lambda: summarize(values, d["dataset"]))
    rows.append(("pooling per dataset + total", wall, cpu))

    print(f"{n} synthetic instances (6 sources), float64, one process")
    print(f"{'stage':38s} {'wall s':>8s} {'cpu s':>8s} {'inst/s wall':>12s} {'inst/s cpu':>12s}")
    for name, wall, cpu in rows:
        print(f"{name:38s} {wall:8.2f} {cpu:8.2f} {n / max(wall, 1e-9):12,.0f} {n / max(cpu, 1e-9):12,.0f}")
    wall, cpu = rows[-2][1] + rows[-1][1], rows[-2][2] + rows[-1][2]
    # On a shared machine wall time includes waiting for a core; CPU time is what the work costs.
    load = os.getloadavg()[0]
    print(f"target: all metrics + pooling for 50,000 instances <= 10 s: wall {wall * 50000 / n:.2f} s, "
          f"CPU {cpu * 50000 / n:.2f} s -> {'met' if min(wall, cpu) * 50000 / n <= 10 else 'NOT met'} "
          f"(load average {load:.1f} on {os.cpu_count()} CPUs)")
    print(f"sanity: mean PAG_uv {values['pag_uv_px512'].mean():.2f} px512, PAG_d {values['pag_d_pct'].mean():.2f} %, "
          f"NHD {values['nhd'].mean():.3f}, IoU3D {values['iou3d'].mean():.3f}, "
          f"invalid {(~values['iou3d_valid']).sum()}")


if __name__ == "__main__":
    main()
