"""`moca3d eval --format omni3d`: GT cuboids with known perturbations, misses and extras; the export
round trip; .pth files; ids of another split; non-finite predictions counted, never hidden."""

import json

import h5py
import numpy as np
import pytest
import torch
from recipes import eval_config, model_config
from test_eval_stage import _tiny_checkpoint, gt_lines

from moca3d_cli.cli import main
from moca3d_cli.data.samples import read_samples
from moca3d_cli.metrics import METRICS
from moca3d_cli.model import build_model, save_checkpoint
from moca3d_cli.stages.eval.evaluate import EXPORT_FILE, run_eval


def _per_instance(out, key="iou3d", group="model"):
    with h5py.File(out / "predictions.h5") as f:
        return dict(zip(f["ann_id"][()].tolist(), f[f"{group}/{key}"][()].tolist(), strict=True))


def xywh(box_xyxy):
    x1, y1, x2, y2 = np.asarray(box_xyxy, dtype=float).tolist()
    return [x1, y1, x2 - x1, y2 - y1]


def perturbed_omni3d(prepared):
    """An Omni3D-evaluator list from the test split's GT cuboids: per instance (by position) exact,
    shifted along its own first edge by 20% (IoU 0.8/1.2), relabelled as a 180° turn (IoU 1), or
    shrunk to half about its centre (IoU 1/8); the first image left out, one extra detection far
    from any GT box in every other image. Returns the list and the expected IoU3D per ann_id."""
    s = read_samples(prepared, split="test")
    image_ids = s.image_id[s.image_index]
    order = list(dict.fromkeys(image_ids.tolist()))
    entries, expected = [], {}
    for k, img in enumerate(order):
        rows = np.flatnonzero(image_ids == img)
        instances = []
        for i in rows:
            box = s.bbox3d_cam[i].astype(np.float64)
            kind = int(i) % 4
            if kind == 1:
                box = box + 0.2 * (box[1] - box[0])
                iou = 0.8 / 1.2
            elif kind == 2:
                box = box[[5, 4, 7, 6, 1, 0, 3, 2]]
                iou = 1.0
            elif kind == 3:
                box = box.mean(axis=0) + 0.5 * (box - box.mean(axis=0))
                iou = 1 / 8
            else:
                iou = 1.0
            instances.append({"image_id": img, "category_id": 0, "bbox": xywh(s.box_px[i]),
                              "score": 0.9, "depth": float(box[:, 2].mean()), "bbox3D": box.tolist()})
            expected[int(s.ann_id[i])] = iou if k else None      # None: the left-out image's GT is missed
        if k == 0:
            continue
        instances.append({"image_id": img, "category_id": 0, "bbox": [0.0, 0.0, 3.0, 3.0], "score": 0.2,
                          "depth": 5.0, "bbox3D": (s.bbox3d_cam[rows[0]].astype(float) + 50.0).tolist()})
        im = s.image_index[rows[0]]
        entries.append({"image_id": img, "K": s.K[rows[0]].astype(float).tolist(), "width": int(s.width[im]),
                        "height": int(s.height[im]), "instances": instances})
    return entries, expected, s


def test_perturbed_gt_cuboids_give_the_expected_iou_and_misses(small_pipeline, tmp_path):
    p = small_pipeline
    entries, expected, s = perturbed_omni3d(p.prepared)
    pred = tmp_path / "peer.json"
    pred.write_text(json.dumps(entries))
    out = tmp_path / "eval"
    metrics = run_eval(eval_config(), p.prepared, out, predictions=pred)     # format detected
    assert metrics["source"]["format"] == "omni3d"
    got = _per_instance(out)
    missed = {a for a, v in expected.items() if v is None}
    assert set(got) == set(expected) - missed and missed
    for ann, iou in got.items():
        assert iou == pytest.approx(expected[ann], abs=1e-6), ann
    for name, block in metrics["datasets"].items():
        rows = s.dataset == name
        n_missed = sum(1 for a in s.ann_id[rows].tolist() if expected[a] is None)
        assert block["n_missed"] == n_missed and block["n"] == rows.sum() - n_missed, name
    assert metrics["total"]["n_missed"] == len(missed)
    assert metrics["matching"]["n_extra"] == len(entries) and metrics["matching"]["n_matched"] == len(got)
    assert metrics["total"]["pag_uv_px512"] > 0           # the shifted and shrunk boxes project elsewhere
    assert metrics["total"]["iou3d_invalid"] == 0


def test_match_threshold_and_category(small_pipeline, tmp_path):
    p = small_pipeline
    entries, expected, _ = perturbed_omni3d(p.prepared)
    pred = tmp_path / "peer.json"
    pred.write_text(json.dumps(entries))
    # the synthetic GT has varied categories; every detection says 0, so requiring the category misses the rest
    m = run_eval(eval_config(match_category=True, omni3d_categories="dataset_ids"), p.prepared, tmp_path / "cat",
                 predictions=pred)
    n_detected = sum(v is not None for v in expected.values())
    assert m["total"]["n"] < n_detected and m["total"]["n"] + m["total"]["n_missed"] == len(expected)
    # a shrunk 2D box (IoU 0.25 with GT) matches at 0.2 and not at the default 0.5
    for e in entries:
        for inst in e["instances"]:
            x, y, w, h = inst["bbox"]
            inst["bbox"] = [x, y, w / 2, h / 2]
    pred.write_text(json.dumps(entries))
    assert main(["-q", "eval", "--predictions", str(pred), "--format", "omni3d", "--prepared", str(p.prepared),
                 "--out", str(tmp_path / "low"), "eval.match_iou=0.2"]) == 0
    assert json.loads((tmp_path / "low" / "metrics.json").read_text())["total"]["n"] == n_detected


def noisy_corner_lines(prepared, sigma_px=3.0, seed=0):
    rng = np.random.default_rng(seed)
    lines = []
    for line in gt_lines(prepared):
        rec = json.loads(line)
        rec["corners_px"] = (np.array(rec["corners_px"]) + rng.normal(0, sigma_px, (8, 2))).tolist()
        rec["depths_m"] = (np.array(rec["depths_m"]) * rng.uniform(0.9, 1.1, 8)).tolist()
        lines.append(json.dumps(rec))
    return lines


@pytest.mark.parametrize("source", ["checkpoint", "noisy corners"])
def test_export_round_trips_to_the_same_metrics(small_pipeline, tmp_path, one_thread, source):
    p = small_pipeline
    if source == "checkpoint":
        ckpt = _tiny_checkpoint(tmp_path / "tiny.safetensors", p.channels)
        first = run_eval(eval_config(device="cpu"), p.prepared, tmp_path / "a", checkpoint=ckpt, features=p.features,
                         export="omni3d")
    else:       # rectified cuboids that overlap the GT: the IoU3D read back is not 0 = 0
        pred = tmp_path / "noisy.jsonl"
        pred.write_text("\n".join(noisy_corner_lines(p.prepared)) + "\n")
        first = run_eval(eval_config(), p.prepared, tmp_path / "a", predictions=pred, export="omni3d")
        assert first["total"]["iou3d"] > 0.2 and first["total"]["iou3d_invalid"] == 0
    exported = tmp_path / "a" / EXPORT_FILE
    records = json.loads(exported.read_text())
    assert all(inst["score"] == 1.0 and "bbox3D" in inst for e in records for inst in e["instances"])
    again = run_eval(eval_config(), p.prepared, tmp_path / "b", predictions=exported, format="omni3d")
    assert again["total"]["n"] == first["total"]["n"] and again["total"]["n_missed"] == 0
    for name in [*first["datasets"], None]:
        a = first["total"] if name is None else first["datasets"][name]
        b = again["total"] if name is None else again["datasets"][name]
        for key in METRICS:
            assert b[key] == pytest.approx(a[key], abs=1e-6), (name, key)
    iou_a, iou_b = _per_instance(tmp_path / "a"), _per_instance(tmp_path / "b")
    assert iou_a.keys() == iou_b.keys()
    np.testing.assert_allclose([iou_b[k] for k in iou_a], list(iou_a.values()), atol=1e-6)


def test_pth_files_with_numpy_arrays_load_and_other_objects_do_not(small_pipeline, tmp_path, capsys):
    import datetime

    p = small_pipeline
    entries, expected, _ = perturbed_omni3d(p.prepared)
    for e in entries:
        e["K"] = np.asarray(e["K"])
        for inst in e["instances"]:
            inst["bbox3D"] = torch.tensor(inst["bbox3D"])
            inst["bbox"] = np.asarray(inst["bbox"], dtype=np.float32)
    torch.save(entries, tmp_path / "peer.pth")
    m = run_eval(eval_config(), p.prepared, tmp_path / "pth", predictions=tmp_path / "peer.pth")
    assert m["total"]["n"] == sum(v is not None for v in expected.values())
    entries[0]["when"] = datetime.date(2026, 1, 1)
    torch.save(entries, tmp_path / "bad.pth")
    rc = main(["eval", "--predictions", str(tmp_path / "bad.pth"), "--prepared", str(p.prepared),
               "--out", str(tmp_path / "bad")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and "datetime.date" in err and not (tmp_path / "bad").exists()


def test_bad_omni3d_files_are_one_line_errors(small_pipeline, tmp_path, capsys):
    p = small_pipeline
    entries, _, _ = perturbed_omni3d(p.prepared)
    train = read_samples(p.prepared, split="train")
    other_split = entries + [{"image_id": int(train.image_id[train.image_index[0]]), "instances": []}]
    bad_box = json.loads(json.dumps(entries))
    bad_box[1]["instances"][0]["bbox3D"] = bad_box[1]["instances"][0]["bbox3D"][:7]
    cases = {"other split": (other_split, "is not an image of split 'test'"),
             "short bbox3D": (bad_box, "entry 1 (image_id"),
             "no list": ({"image_id": 1}, "expected a list with one entry per image"),
             "repeated image": ([entries[0], entries[0]], "already given by entry 0")}
    for name, (content, message) in cases.items():
        pred = tmp_path / "bad.json"
        pred.write_text(json.dumps(content))
        rc = main(["eval", "--predictions", str(pred), "--format", "omni3d", "--prepared", str(p.prepared),
                   "--out", str(tmp_path / "eval")])
        err = capsys.readouterr().err.strip()
        assert rc == 1 and len(err.splitlines()) == 1 and message in err and str(pred) in err, (name, err)
        assert not (tmp_path / "eval").exists()


def test_absurd_corner_is_counted_and_json_stays_strict(small_pipeline, tmp_path):
    p = small_pipeline
    lines = gt_lines(p.prepared)
    rec = json.loads(lines[0])
    rec["corners_px"][0] = [1e300, 5.0]
    pred = tmp_path / "pred.jsonl"
    pred.write_text("\n".join([json.dumps(rec)] + lines[1:]) + "\n")
    out = tmp_path / "eval"
    m = run_eval(eval_config(), p.prepared, out, predictions=pred)
    assert m["total"]["n"] == len(lines) and m["total"]["n_invalid"]["pag_uv_px512"] == 1
    assert m["total"]["pag_uv_px512"] == pytest.approx(0.0, abs=2e-3)
    text = (out / "metrics.json").read_text()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON token {c}"))
    assert sum(b["n_invalid"]["pag_uv_px512"] for b in m["datasets"].values()) == 1


def test_nan_checkpoint_fails_instead_of_null_metrics(small_pipeline, tmp_path, capsys, one_thread):
    p = small_pipeline
    cfg = model_config(feature_channels=p.channels, d_model=32, nhead=2, encoder_layers=1, decoder_layers=1,
                       dim_feedforward=64, heatmap_size=64)
    model = build_model(cfg).eval()
    with torch.no_grad():
        for param in model.parameters():
            param.fill_(float("nan"))
    ckpt = save_checkpoint(tmp_path / "nan.safetensors", model, cfg)
    out = tmp_path / "eval"
    rc = main(["eval", "--checkpoint", str(ckpt), "--features", str(p.features), "--prepared", str(p.prepared),
               "--out", str(out), "--device", "cpu"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and "non-finite or absurd" in err and len(err.splitlines()) == 1
    assert not out.exists()
