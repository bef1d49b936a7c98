"""A Cube R-CNN-style `instances_predictions.pth` built from the synthetic GT, written as Cube R-CNN
writes it (bbox XYWH, contiguous category ids + category_meta.json beside, K as an array, up to
100 detections per image down to low scores): low-score duplicates with a worse 3D box, clutter,
a corner behind the camera, a NaN box, a sheared box, images without predictions. It scores as
the GT it came from; the bad detections are dropped and counted; `--ap` reads 100 % AP3D."""

import json

import h5py
import numpy as np
import pytest
import torch
from recipes import eval_config

from moca3d_cli.cli import main
from moca3d_cli.data.cubercnn_outputs import category_meta
from moca3d_cli.data.omni3d_ground_truth import split_index
from moca3d_cli.data.samples import read_samples
from moca3d_cli.stages.eval.ap import AP_FILE, OMNI3D_ROWS
from moca3d_cli.stages.eval.evaluate import run_eval


def _xywh(b):
    return [float(b[0]), float(b[1]), float(b[2] - b[0]), float(b[3] - b[1])]


def model_meta(names_by_id):
    """A model's category_meta.json with three classes the GT does not have first: its contiguous ids
    are then no GT ids, and only the names map them."""
    gt = category_meta(names_by_id)
    classes = ["unseen a", "unseen b", "unseen c"] + gt["thing_classes"]
    return {"thing_classes": classes, "thing_dataset_id_to_contiguous_id": {str(1000 + i): i
                                                                            for i in range(len(classes))}}


def cubercnn_file(prepared, folder, with_meta=True):
    """(path of instances_predictions.pth, number of GT instances with a prediction)."""
    s = read_samples(prepared, split="test")
    _, category, names = split_index(prepared, "test")
    meta = model_meta(names)
    contiguous = {i: meta["thing_classes"].index(n) for i, n in names.items()}
    image_ids = s.image_id[s.image_index]
    order = list(dict.fromkeys(image_ids.tolist()))
    rng = np.random.default_rng(0)
    entries, covered = [], 0
    for k, img in enumerate(order):
        rows = np.flatnonzero(image_ids == img)
        instances = []
        for i in rows if k % 5 else []:                # every fifth image: no predictions at all
            covered += 1
            box = s.bbox3d_cam[i].astype(np.float64)
            cat = contiguous[category[int(s.ann_id[i])]]
            instances.append({"image_id": img, "category_id": cat, "bbox": _xywh(s.box_px[i]), "score": 0.9,
                              "depth": float(box[:, 2].mean()), "bbox3D": box.tolist()})
            # a low-score duplicate with the same 2D box and a worse 3D box: it must not take the GT
            instances.append({"image_id": img, "category_id": cat, "bbox": _xywh(s.box_px[i]), "score": 0.06,
                              "depth": float(box[:, 2].mean()) + 1, "bbox3D": (box + [0.3, 0, 1.0]).tolist()})
        for _ in range(3):                             # clutter
            x, y = rng.uniform(0, 50, 2)
            far = s.bbox3d_cam[rows[0]].astype(np.float64) + [20, 0, 30]
            instances.append({"image_id": img, "category_id": 0, "bbox": [x, y, 8.0, 8.0], "score": 0.02,
                              "depth": float(far[:, 2].mean()), "bbox3D": far.tolist()})
        entries.append({"image_id": img, "K": s.K[rows[0]].astype(np.float64), "width": 640, "height": 480,
                        "instances": instances})
    bad = entries[1]["instances"]
    behind = np.array(bad[0]["bbox3D"]) - [0, 0, 100]
    sheared = np.array(bad[0]["bbox3D"]) + np.outer(np.arange(8) % 2, [0.3, 0, 0])
    nan = np.array(bad[0]["bbox3D"])
    nan[3, 1] = np.nan
    for box3d in (behind, sheared, nan):
        bad.append({**bad[0], "score": 0.5, "bbox3D": torch.tensor(box3d)})
    folder.mkdir(parents=True)
    torch.save(entries, folder / "instances_predictions.pth")
    if with_meta:
        (folder.parent.parent / "category_meta.json").write_text(json.dumps(meta))   # in OUTPUT_DIR, as Cube R-CNN
    return folder / "instances_predictions.pth", covered


def test_cubercnn_file_scores_as_its_gt(small_pipeline, tmp_path):
    p = small_pipeline
    path, covered = cubercnn_file(p.prepared, tmp_path / "output" / "inference" / "omni3d_test")
    out = tmp_path / "eval"
    # against the annotations prepare kept (the prepared-subset form, by name): every GT is one we made a box for
    m = run_eval(eval_config(match_category=True, ap_ground_truth="prepared"), p.prepared, out, predictions=path,
                 ap=True)
    total = m["total"]
    assert total["n"] == covered and total["n_missed"] > 0
    assert total["iou3d"] == pytest.approx(1.0, abs=1e-6) and total["pag_uv_px512"] == pytest.approx(0, abs=1e-3)
    assert total["nhd"] == pytest.approx(0, abs=1e-6)
    assert m["matching"]["n_invalid_detections"] == {"non_finite": 1, "empty_bbox": 0, "behind_camera": 1,
                                                     "not_cuboid": 1}
    with h5py.File(out / "predictions.h5") as f:
        assert np.allclose(f["model/iou3d"][()], 1.0, atol=1e-6)
    ap = json.loads((out / AP_FILE).read_text())
    assert ap["n_gt"] == covered + total["n_missed"]
    # every missed GT lowers recall: AP3D is the covered share at every threshold (all detections exact)
    for key in ("AP3D", "AP3D@15", "AP3D@25", "AP3D@50"):
        assert ap["total"][key] <= 100.0 and ap["total"][key] > 50.0
    assert set(ap["categories"]) <= set(split_index(p.prepared, "test")[2].values())
    # Omni3D's summary rows: the synthetic sources map onto the benchmarks by name; `Omni3D` takes
    # every image, so it is the mean of the total's per-category APs over Omni3D's 50 categories
    rows = ap["omni3d"]
    assert list(rows) == ["Omni3D_Out", "Omni3D_In", "Omni3D"]
    assert rows["Omni3D_Out"]["sources"] == sorted(s for s in ap["datasets"] if "kitti" in s.lower()
                                                   or "nuscenes" in s.lower()) != []
    assert rows["Omni3D_In"]["sources"] == sorted(s for s in ap["datasets"] if "SUNRGBD" in s) != []
    assert rows["Omni3D"]["sources"] == sorted(ap["datasets"])
    per_category = [v["AP3D"] for n, v in ap["categories"].items() if n in OMNI3D_ROWS["Omni3D"][1]
                    and v["AP3D"] is not None]
    assert rows["Omni3D"]["AP3D"] == pytest.approx(np.mean(per_category), abs=1e-3)
    assert rows["Omni3D"]["n_categories"] == len(per_category) and rows["Omni3D"]["of_categories"] == 50
    assert rows["Omni3D_Out"]["of_categories"] == 11 and 0 < rows["Omni3D_Out"]["n_categories"] <= 11


def test_cubercnn_file_with_every_image_predicted_reads_100_ap3d(small_pipeline, tmp_path):
    p = small_pipeline
    path, covered = cubercnn_file(p.prepared, tmp_path / "output" / "inference" / "omni3d_test")
    entries = torch.load(path, weights_only=False)
    s = read_samples(p.prepared, split="test")
    image_ids = s.image_id[s.image_index]
    _, category, names = split_index(p.prepared, "test")
    classes = model_meta(names)["thing_classes"]
    contiguous = {i: classes.index(n) for i, n in names.items()}
    for e in entries:
        if not any(inst["score"] == 0.9 for inst in e["instances"]):
            for i in np.flatnonzero(image_ids == e["image_id"]):
                box = s.bbox3d_cam[i].astype(np.float64)
                e["instances"].append({"image_id": e["image_id"], "category_id": contiguous[category[int(s.ann_id[i])]],
                                       "bbox": _xywh(s.box_px[i]), "score": 0.9, "depth": float(box[:, 2].mean()),
                                       "bbox3D": box.tolist()})
    torch.save(entries, path)
    m = run_eval(eval_config(ap_ground_truth="prepared"), p.prepared, tmp_path / "eval", predictions=path, ap=True)
    assert m["total"]["n_missed"] == 0
    ap = json.loads((tmp_path / "eval" / AP_FILE).read_text())
    for key in ("AP3D", "AP3D@15", "AP3D@25", "AP3D@50"):
        assert ap["total"][key] == pytest.approx(100.0), key
    for name, row in [*ap["datasets"].items(), *ap["omni3d"].items()]:
        assert row["AP3D"] == pytest.approx(100.0), name


def test_contiguous_ids_without_category_meta_are_one_line(small_pipeline, tmp_path, capsys):
    p = small_pipeline
    path, _ = cubercnn_file(p.prepared, tmp_path / "output" / "inference" / "omni3d_test", with_meta=False)
    assert max(split_index(p.prepared, "test")[2]) < 3 + len(split_index(p.prepared, "test")[2])
    rc = main(["eval", "--predictions", str(path), "--prepared", str(p.prepared), "--out", str(tmp_path / "e"),
               "--ap"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and "eval.omni3d_categories=FILE" in err, err
    assert not (tmp_path / "e").exists()


def test_bad_settings_and_ap_without_detections_are_one_line(small_pipeline, tmp_path, capsys):
    from test_eval_stage import gt_lines

    p = small_pipeline
    path, _ = cubercnn_file(p.prepared, tmp_path / "output" / "inference" / "omni3d_test")
    lines = tmp_path / "gt.jsonl"
    lines.write_text("\n".join(gt_lines(p.prepared)) + "\n")
    cases = [([str(path), "eval.min_score=1.5"], "eval.min_score must be in [0, 1]"),
             ([str(path), "eval.ap_min_height_frac=2"], "eval.ap_min_height_frac"),
             ([str(path), "eval.omni3d_categories=/nonexistent/category_meta.json"], "eval.omni3d_categories"),
             ([str(lines), "--ap"], "--ap scores detections")]
    for args, message in cases:
        rc = main(["eval", "--prepared", str(p.prepared), "--out", str(tmp_path / "e"), "--predictions", *args])
        err = capsys.readouterr().err.strip()
        assert rc == 1 and len(err.splitlines()) == 1 and message in err, (args, err)
        assert not (tmp_path / "e").exists()


def test_xyxy_writers_and_min_score(small_pipeline, tmp_path):
    p = small_pipeline
    path, covered = cubercnn_file(p.prepared, tmp_path / "output" / "inference" / "omni3d_test")
    entries = torch.load(path, weights_only=False)
    for e in entries:
        for inst in e["instances"]:
            x, y, w, h = inst["bbox"]
            inst["bbox"] = [x, y, x + w, y + h]
    torch.save(entries, path)
    m = run_eval(eval_config(omni3d_bbox="xyxy", min_score=0.5), p.prepared, tmp_path / "eval", predictions=path)
    assert m["total"]["n"] == covered and m["total"]["iou3d"] == pytest.approx(1.0, abs=1e-6)
    # only the 0.9 detections and the three bad boxes (0.5, dropped as invalid before the score cut) pass
    assert m["matching"]["n_below_min_score"] == m["matching"]["n_detections"] - covered - 3


def cubercnn_output(prepared, output, with_meta=True):
    """Cube R-CNN's own layout: OUTPUT_DIR/inference/iter_final/<Source>_test/instances_predictions.pth, one
    file per test set, category_meta.json in OUTPUT_DIR. Returns (per-set files, GT instances covered)."""
    from moca3d_cli.data.omni3d_ground_truth import split_image_sources

    whole, covered = cubercnn_file(prepared, output / "whole" / "inference", with_meta=False)
    entries = torch.load(whole, weights_only=False)
    sources = split_image_sources(prepared, "test")
    files = []
    for source in sorted(set(sources.values())):
        folder = output / "inference" / "iter_final" / f"{source}_test"
        folder.mkdir(parents=True)
        torch.save([e for e in entries if sources[e["image_id"]] == source], folder / "instances_predictions.pth")
        files.append(folder / "instances_predictions.pth")
    if with_meta:
        _, _, names = split_index(prepared, "test")
        (output / "category_meta.json").write_text(json.dumps(model_meta(names)))
    return files, covered


def test_cubercnn_output_folder_two_test_sets_score_as_their_gt(small_pipeline, tmp_path, capsys):
    p = small_pipeline
    files, covered = cubercnn_output(p.prepared, tmp_path / "output")
    assert len(files) >= 2
    aps = []
    for given, name in ((tmp_path / "output" / "inference" / "iter_final", "dir"), (files, "files")):
        m = run_eval(eval_config(match_category=True), p.prepared, tmp_path / name, predictions=given, ap=True)
        assert m["total"]["n"] == covered and m["total"]["iou3d"] == pytest.approx(1.0, abs=1e-6)
        assert m["model_name"] == "output" and len(m["source"]["files"]) == len(files)
        ap = json.loads((tmp_path / name / AP_FILE).read_text())
        assert set(ap["datasets"]) == {f.parent.name[:-5] for f in files}
        aps.append(ap["total"])
    # the folder and the files are one merged set; every kept GT found, so its AP is its share of Omni3D's GT
    assert aps[0] == aps[1] and aps[0]["AP3D"] > 20
    m = run_eval(eval_config(match_category=True, ap_ground_truth="prepared"), p.prepared, tmp_path / "sub",
                 predictions=files, ap=True)
    assert json.loads((tmp_path / "sub" / AP_FILE).read_text())["total"]["AP3D"] > 50
    capsys.readouterr()
    # one test set alone: its categories still map, and the other sources' GT are said to count as missed
    one = max(files, key=lambda f: sum(i["score"] == 0.9 for e in torch.load(f, weights_only=False)
                                                  for i in e["instances"]))
    m = run_eval(eval_config(), p.prepared, tmp_path / "one", predictions=one, ap=True)
    said = " ".join(capsys.readouterr().out.split())
    assert m["total"]["n_missed"] > 0 and "count as missed" in said and "eval.datasets" in said
    assert json.loads((tmp_path / "one" / AP_FILE).read_text())["datasets"][one.parent.name[:-5]]["AP3D"] > 0


def test_cubercnn_output_without_meta_names_where_it_looked(small_pipeline, tmp_path, capsys):
    p = small_pipeline
    files, _ = cubercnn_output(p.prepared, tmp_path / "output", with_meta=False)
    rc = main(["eval", "--predictions", str(files[0]), "--predictions", str(files[1]), "--prepared", str(p.prepared),
               "--out", str(tmp_path / "e"), "--ap"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1, err
    assert "eval.omni3d_categories=FILE" in err and str((tmp_path / "output").resolve()) in err
    assert str(files[0].parent.resolve()) in err and not (tmp_path / "e").exists()
    # the same file twice, and a folder without Cube R-CNN's files, are one line each
    for args in (["--predictions", str(files[0])] * 2, ["--predictions", str(tmp_path)]):
        rc = main(["eval", *args, "--prepared", str(p.prepared), "--out", str(tmp_path / "e")])
        err = capsys.readouterr().err.strip()
        assert rc == 1 and len(err.splitlines()) == 1, err
