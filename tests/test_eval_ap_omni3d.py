"""`eval --ap` on Omni3D's test GT: the split's raw Omni3D files that prepare read, every annotation
of them (those prepare dropped included) with Omni3D's ignore rules, equals pycocotools' COCOeval run
on those raw files (Omni3D's ignore flags; its IoU made the exact 3D IoU in 3D, as in
test_metrics_ap); the prepared-subset form, by name, scores the same detections lower (what it
kept is all the GT it knows, so a detection of a dropped object is a false positive)."""

import json

import numpy as np
import pytest
import torch
from recipes import eval_config
from test_metrics_ap import cocoeval

from moca3d_cli.cli import main
from moca3d_cli.data.cubercnn_outputs import category_meta
from moca3d_cli.stages.eval.ap import AP_FILE
from moca3d_cli.stages.eval.evaluate import run_eval

IGNORE_NAMES = ("dontcare", "ignore", "void")


def _raw(p):
    files = sorted((p.synth / "Omni3D").glob("*_test.json"))
    return [json.loads(f.read_text()) for f in files]


def _box(a):
    """The evaluator's 2D box (TRUNC_2D_BOXES): the truncated projected box unless it is all -1, else projected."""
    return a["bbox2D_trunc"] if not all(v == -1 for v in a["bbox2D_trunc"]) else a["bbox2D_proj"]


def is_ignore(a, height, cfg):
    """Cube R-CNN's is_ignore (cubercnn/data/datasets.py), written out from its text, with eval's thresholds."""
    if a.get("behind_camera") or not a.get("valid3D", True):
        return True
    h = _box(a)[3] - _box(a)[1]
    return bool(min(a["dimensions"]) <= 0 or a["center_cam"][2] > cfg.ap_max_depth_m
                or a.get("lidar_pts", -1) == 0 or a.get("segmentation_pts", -1) == 0 or a.get("depth_error", -1) > 0.5
                or h <= cfg.ap_min_height_frac * height or h >= cfg.ap_max_height_frac * height
                or (a.get("truncation", -1) >= 0 and a["truncation"] >= cfg.ap_truncation_max)
                or (a.get("visibility", -1) >= 0 and a["visibility"] <= cfg.ap_visibility_min)
                or a["category_name"] in IGNORE_NAMES)


def detections(p, folder, seed=0):
    """A Cube R-CNN file (XYWH, contiguous ids, category_meta.json beside it) detecting ~80 % of every raw
    test annotation, dropped ones included, with jittered boxes and random scores, and a false box per image.
    Returns (path, GT rows, detection rows) in test_metrics_ap's row layout, categories renumbered 0..K-1."""
    rng = np.random.default_rng(seed)
    raw = _raw(p)
    names = {c["id"]: c["name"] for d in raw for c in d["categories"]}
    meta = category_meta(names)
    contiguous = {int(k): v for k, v in meta["thing_dataset_id_to_contiguous_id"].items()}
    gt, det, entries = [], [], []
    for d in raw:
        heights = {im["id"]: im["height"] for im in d["images"]}
        for im in d["images"]:
            entries.append({"image_id": im["id"], "K": im["K"], "width": im["width"], "height": im["height"],
                            "instances": []})
        by_image = {e["image_id"]: e for e in entries}
        for a in d["annotations"]:
            box3d = np.array(a["bbox3D_cam"])
            gt.append((a["image_id"], contiguous[a["category_id"]], _box(a), box3d, a["center_cam"][2],
                       is_ignore(a, heights[a["image_id"]], eval_config())))
            if rng.random() < 0.2:
                continue
            b2 = np.array(_box(a)) + rng.normal(0, 2.0, 4)
            b3 = box3d + rng.normal(0, 0.15, 3)
            score = float(rng.uniform(0.05, 1))
            det.append((a["image_id"], contiguous[a["category_id"]], b2.tolist(), b3, float(b3[:, 2].mean()), score))
        for im in d["images"]:
            cat = int(rng.integers(0, len(names)))
            b3 = np.array(d["annotations"][0]["bbox3D_cam"]) + [5.0, 0, 20.0]
            det.append((im["id"], cat, [10.0, 10.0, 40.0, 50.0], b3, float(b3[:, 2].mean()), float(rng.random())))
    for img, cat, b2, b3, depth, score in det:
        by_image[img] = next(e for e in entries if e["image_id"] == img)
        by_image[img]["instances"].append({"image_id": img, "category_id": cat, "score": score, "depth": depth,
                                           "bbox": [b2[0], b2[1], b2[2] - b2[0], b2[3] - b2[1]],
                                           "bbox3D": b3.tolist()})
    folder.mkdir(parents=True)
    torch.save(entries, folder / "instances_predictions.pth")
    (folder / "category_meta.json").write_text(json.dumps(meta))
    return folder / "instances_predictions.pth", gt, det, len(names)


def test_ap_on_the_raw_test_files_equals_pycocotools(small_pipeline, tmp_path):
    p = small_pipeline
    path, gt, det, n_cats = detections(p, tmp_path / "output")
    kept = sum(len(json.loads(f.read_text())["annotations"]) for f in (p.prepared / "annotations").glob("*_test.json"))
    n_scored = sum(not g[5] for g in gt)
    assert n_scored > kept                                  # the file detects objects prepare dropped
    cfg = eval_config(ap_proximity_sources=[])              # COCOeval knows no proximity evaluation
    assert cfg.ap_ground_truth == "omni3d" and cfg.ap_min_height_frac == 0.0625   # Cube R-CNN's do_test
    run_eval(cfg, p.prepared, tmp_path / "eval", predictions=path, ap=True)
    ap = json.loads((tmp_path / "eval" / AP_FILE).read_text())
    assert ap["n_gt"] == len(gt) and ap["n_gt_ignored"] == sum(g[5] for g in gt) and ap["ground_truth"] == "omni3d"
    for mode, key in (("2D", "AP2D"), ("3D", "AP3D")):
        precision = cocoeval(gt, det, mode, n_cats=n_cats).eval["precision"][..., 0, 2]
        ref = 100 * float(np.mean(precision[precision > -1]))
        assert 20 < ref < 95 and ap["total"][key] == pytest.approx(ref, abs=1e-3), (mode, ref)
    # the prepared subset, asked for by name: fewer GT, the dropped objects' detections false positives
    run_eval(eval_config(ap_proximity_sources=[], ap_ground_truth="prepared"), p.prepared, tmp_path / "sub",
             predictions=path, ap=True)
    sub = json.loads((tmp_path / "sub" / AP_FILE).read_text())
    assert sub["n_gt"] == kept and sub["total"]["AP2D"] < ap["total"]["AP2D"]


def test_raw_test_file_moved_or_changed_is_one_line(small_pipeline, tmp_path, capsys):
    import shutil

    p = small_pipeline
    prepared = tmp_path / "prepared"
    shutil.copytree(p.prepared, prepared)
    path, *_ = detections(p, tmp_path / "output")
    manifest = json.loads((prepared / "manifest.json").read_text())
    test_input = next(i for i in manifest["inputs"] if i["role"].endswith("_test"))
    test_input["path"] = str(tmp_path / "gone.json")
    (prepared / "manifest.json").write_text(json.dumps(manifest))
    rc = main(["eval", "--predictions", str(path), "--prepared", str(prepared), "--out", str(tmp_path / "e"), "--ap"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and "gone.json" in err and "eval.ap_ground_truth=prepared" in err
    assert not (tmp_path / "e").exists()
