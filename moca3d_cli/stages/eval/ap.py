"""`moca3d eval --ap`: Omni3D's detection metrics (metrics_ap) on an Omni3D-format predictions file.

Ground truth is the evaluated split's annotations with Omni3D's ignore flags (its `is_ignore` under
the recipe's `eval.ap_*` thresholds), its 2D box (truncated projected, else projected, else tight)
and its centre depth; images of the split without a kept annotation are still scored, so their
detections count as false positives, as in Omni3D. Detections are the file's valid ones scoring
≥ eval.min_score whose category the GT has. Categories are averaged; per source only that source's
images count; sources named in `eval.ap_proximity_sources` (a substring of the source name, as
Omni3D tests it) are scored by proximity. Every number is in percent, as Omni3D prints it.

Omni3D's summary rows (its evaluator's `Omni3D_Out`, `Omni3D_In` and `Omni3D` table, the paper's
benchmarks): a row's AP is the mean per-category AP over the benchmark's categories (11 outdoor, 38
indoor, all 50), on the images of its sources (KITTI and nuScenes; SUN RGB-D, ARKitScenes and
Hypersim; all) — what Cube R-CNN's evaluator prints when run on those test sets. A source belongs to
a benchmark when one of its dataset names is in the source's name, case aside, so the synthetic
SynKITTI, SynNuScenes and SynSUNRGBD count as KITTI, nuScenes and SUN RGB-D (SynObjectron is in
`Omni3D` only). As per source, the mean is over the benchmark's categories that have a non-ignored
GT there (`n_categories` of `of_categories`), where Omni3D's is NaN unless every one is present.
"""

from __future__ import annotations

import numpy as np

from ... import metrics_ap
from ...data.omni3d_ground_truth import ap_ground_truth, omni3d_test_gt, raw_test_files, split_image_sources
from ...data.samples import Samples

AP_FILE = "ap.json"
# key in ap.json, (mode, summary key)
COLUMNS = {"AP2D": ("2D", "AP"), "AP3D": ("3D", "AP"), "AP3D@15": ("3D", "AP15"), "AP3D@25": ("3D", "AP25"),
           "AP3D@50": ("3D", "AP50"), "AP3D-N": ("3D", "AP_near"), "AP3D-M": ("3D", "AP_medium"),
           "AP3D-F": ("3D", "AP_far")}


# The benchmarks' categories (cubercnn/data/builtin.py, get_omni3d_categories).
OMNI3D_OUT_CATEGORIES = frozenset({"cyclist", "pedestrian", "trailer", "bus", "motorcycle", "car", "barrier", "truck",
                                   "van", "traffic cone", "bicycle"})
OMNI3D_IN_CATEGORIES = frozenset({
    "stationery", "sink", "table", "floor mat", "bottle", "bookcase", "bin", "blinds", "pillow", "bicycle",
    "refrigerator", "night stand", "chair", "sofa", "books", "oven", "towel", "cabinet", "window", "curtain", "bathtub",
    "laptop", "desk", "television", "clothes", "stove", "cup", "shelves", "box", "shoes", "mirror", "door", "picture",
    "lamp", "machine", "counter", "bed", "toilet"})
# row -> (its sources' dataset names, None for every source; its categories), in Omni3D's print order
OMNI3D_ROWS = {"Omni3D_Out": (("KITTI", "nuScenes"), OMNI3D_OUT_CATEGORIES),
               "Omni3D_In": (("SUNRGBD", "ARKitScenes", "Hypersim"), OMNI3D_IN_CATEGORIES),
               "Omni3D": (None, OMNI3D_OUT_CATEGORIES | OMNI3D_IN_CATEGORIES | {"camera", "cereal box"})}


def _ground_truth(samples: Samples, pred, cfg, prepared):
    """(GT arrays image, category, 2D box, 3D box, depth, ignore; image id -> source; sources scored; files
    read). `eval.ap_ground_truth`: omni3d, every annotation of the raw test files with Omni3D's ignore
    rules; prepared, the annotations prepare kept (module docstring)."""
    rules = {"truncation_max": cfg.ap_truncation_max, "visibility_min": cfg.ap_visibility_min,
             "min_height_frac": cfg.ap_min_height_frac, "max_height_frac": cfg.ap_max_height_frac,
             "max_depth_m": cfg.ap_max_depth_m}
    if cfg.ap_ground_truth == "prepared":
        ignore, depth, box = ap_ground_truth(prepared, cfg.split, samples.ann_id, rules, samples.box_px)
        box3d = samples.bbox3d_cam.astype(np.float64)
        depth = np.where(np.isfinite(depth), depth, box3d[..., 2].mean(axis=1))
        arrays = (samples.image_id[samples.image_index].astype(np.int64), pred.gt_category, box, box3d, depth, ignore)
        return arrays, split_image_sources(prepared, cfg.split), sorted(set(samples.dataset.tolist())), []
    from ...artifacts import read_manifest

    ignore_names = read_manifest(prepared, "prepared").get("params", {}).get("ignore_names", [])
    gt = omni3d_test_gt(raw_test_files(prepared, cfg.split), rules, ignore_names, pred.model_categories)
    wanted = sorted(cfg.datasets) if cfg.datasets else sorted(set(gt.image_source.values()))
    keep = np.isin(gt.image, np.array([i for i, s in gt.image_source.items() if s in wanted], dtype=np.int64))
    arrays = (gt.image[keep], gt.category[keep], gt.box_px[keep], gt.bbox3d_cam[keep], gt.depth_m[keep],
              gt.ignore[keep])
    return arrays, gt.image_source, wanted, gt.files


def _boxes(samples: Samples, pred, cfg, prepared):
    """(GT, detections) per mode, the image sources, the scored images, sources and GT files."""
    (gt_image, gt_category, box, box3d, depth, ignore), sources, wanted, files = _ground_truth(samples, pred, cfg,
                                                                                            prepared)
    images = np.array(sorted(i for i, s in sources.items() if s in wanted), dtype=np.int64)
    d = pred.detections
    keep = np.flatnonzero((d.score >= cfg.min_score) & np.isin(d.image_id, images) & (d.category_id >= 0))
    area = (box[:, 2] - box[:, 0]) * (box[:, 3] - box[:, 1])
    det_box = d.bbox_px[keep]
    det_area = (det_box[:, 2] - det_box[:, 0]) * (det_box[:, 3] - det_box[:, 1])
    out = {}
    for mode, gt_range, det_range in (("2D", area, det_area), ("3D", depth, d.depth_m[keep])):
        out[mode] = (metrics_ap.Boxes(gt_image, gt_category, box, box3d, gt_range, ignore=ignore),
                     metrics_ap.Boxes(d.image_id[keep], d.category_id[keep], det_box, d.bbox3d_cam[keep], det_range,
                                      score=d.score[keep]))
    return out, sources, images, wanted, files


def _omni3d_row(summarize_images, members, wanted, names: dict, categories: np.ndarray, sources: dict,
                images: np.ndarray) -> dict:
    """One of Omni3D's summary rows (module docstring): AP2D and AP3D in percent, the sources and
    how many of the benchmark's categories it averages."""
    theirs = sorted({s for s in sources.values() if members is None or any(m.casefold() in s.casefold()
                                                                            for m in members)})
    subset = np.array([i for i in images.tolist() if sources[i] in theirs], dtype=np.int64)
    row = {"AP2D": None, "AP3D": None, "n_categories": 0, "of_categories": len(wanted), "sources": theirs}
    if not subset.size:
        return row
    summary = summarize_images(subset)
    ours = [k for k, c in enumerate(categories.tolist()) if names.get(int(c)) in wanted]
    for key, mode in (("AP2D", "2D"), ("AP3D", "3D")):
        ap = np.array([summary[mode]["per_category"][k] for k in ours], dtype=np.float64)
        ap = ap[np.isfinite(ap)]
        row[key] = _percent(float(ap.mean())) if ap.size else None
        if mode == "3D":
            row["n_categories"] = int(ap.size)
    return row


def _percent(v: float):
    return None if not np.isfinite(v) else round(100.0 * v, 4)


def ap_metrics(samples: Samples, pred, cfg, prepared) -> dict:
    """ap.json's content: {"total": {AP2D, AP3D, ...}, "datasets": {source: ...}, "categories": {name:
    {AP2D, AP3D}}, settings}."""
    sides, sources, images, wanted, files = _boxes(samples, pred, cfg, prepared)
    categories = np.array(sorted(c for c in set(sides["3D"][0].category.tolist()) if c >= 0), dtype=np.int64)
    prox = np.array([i for i in images.tolist() if any(p in sources[i] for p in cfg.ap_proximity_sources)],
                    dtype=np.int64)
    matches = {mode: metrics_ap.match(gt, det, mode, proximity_images=prox) for mode, (gt, det) in sides.items()}

    def block(subset):
        summary = {mode: metrics_ap.summarize(metrics_ap.accumulate(*sides[mode], matches[mode], categories,
                                                                    subset), mode) for mode in sides}
        return summary, {k: _percent(summary[m][key]) for k, (m, key) in COLUMNS.items()}

    total_summary, total = block(None)
    datasets = {name: block(np.array([i for i in images.tolist() if sources[i] == name], dtype=np.int64))[1]
                for name in wanted}
    names = pred.category_names or {}
    per_category = {names.get(int(c), str(c)): {"AP2D": _percent(total_summary["2D"]["per_category"][k]),
                                                 "AP3D": _percent(total_summary["3D"]["per_category"][k])}
                    for k, c in enumerate(categories.tolist())}
    omni3d = {row: _omni3d_row(lambda subset: block(subset)[0], members, wanted, names, categories, sources, images)
              for row, (members, wanted) in OMNI3D_ROWS.items()}
    return {"total": total, "datasets": datasets, "categories": per_category, "omni3d": omni3d,
            "n_gt": int(sides["3D"][0].image.size), "n_gt_ignored": int(sides["3D"][0].ignore.sum()),
            "n_detections": int(sides["3D"][1].image.size), "n_images": int(images.size),
            "proximity_sources": list(cfg.ap_proximity_sources), "min_score": cfg.min_score,
            "ground_truth": cfg.ap_ground_truth, "ground_truth_files": files}


def ap_table(ap: dict):
    from rich.table import Table

    t = Table(title=f"Omni3D AP (%), {ap['n_images']} images, {ap['n_gt']} GT ({ap['n_gt_ignored']} ignored), "
                    f"{ap['n_detections']} detections")
    t.add_column("dataset", overflow="fold", min_width=10)
    for key in COLUMNS:
        t.add_column(key, justify="right", overflow="fold")
    for name, row in [*ap["datasets"].items(), ("TOTAL", ap["total"])]:
        t.add_row(name, *["–" if row[k] is None else f"{row[k]:.2f}" for k in COLUMNS],
                  style="bold" if name == "TOTAL" else None)
    return t


def omni3d_table(ap: dict):
    """Omni3D's summary rows as its evaluator prints them, with the categories each one averages."""
    from rich.table import Table

    t = Table(title="Omni3D benchmarks (%): mean over the benchmark's categories present, on its sources' images")
    t.add_column("benchmark", overflow="fold", min_width=10)
    for key in ("AP2D", "AP3D", "categories", "sources"):
        t.add_column(key, justify="left" if key == "sources" else "right", overflow="fold")
    for name, row in ap["omni3d"].items():
        t.add_row(name, *["–" if row[k] is None else f"{row[k]:.2f}" for k in ("AP2D", "AP3D")],
                  f"{row['n_categories']}/{row['of_categories']}", ", ".join(row["sources"]) or "–")
    return t
