"""`moca3d eval --predictions predict_out/predictions.jsonl`: predict's output on a 2D detector's
boxes scored as a 3D detector, no conversion script: a real predict run reads and matches every
detection; lines carrying the GT's corners score as the GT (metric boxes rebuilt with the prepared
K from virtual depths); bad lines are one error line."""

import json

import numpy as np
import pytest
from recipes import eval_config
from test_predict_many import tiny_checkpoint

from moca3d_cli.cli import main
from moca3d_cli.data.omni3d_ground_truth import split_index
from moca3d_cli.data.samples import read_samples
from moca3d_cli.stages.eval.ap import AP_FILE
from moca3d_cli.stages.eval.evaluate import run_eval


def detections(prepared):
    """A stand-in 2D detector on the test split: every GT tight box, its category, by file name."""
    s = read_samples(prepared, split="test")
    _, category, _ = split_index(prepared, "test")
    return [{"file_name": str(s.file_path[s.image_index[i]]), "bbox": [float(x1), float(y1), float(x2 - x1),
                                                                     float(y2 - y1)],
             "score": 0.5 + 0.4 * (i % 3) / 2, "category_id": category[int(s.ann_id[i])]}
            for i, (x1, y1, x2, y2) in enumerate(s.box_px.astype(np.float64))]


@pytest.fixture(scope="module")
def predicted(small_pipeline, tmp_path_factory):
    p = small_pipeline
    root = tmp_path_factory.mktemp("predict_eval")
    dets = detections(p.prepared)
    (root / "dets.json").write_text(json.dumps(dets))
    checkpoint = tiny_checkpoint(root / "tiny.safetensors", channels=p.channels)
    assert main(["predict", str(p.synth), "--detections", str(root / "dets.json"), "--checkpoint", str(checkpoint),
                 "--backbone", str(p.backbone), "--out", str(root / "pred"), "--device", "cpu", "--quiet"]) == 0
    return root / "pred" / "predictions.jsonl", len(dets)


def test_predict_output_is_read_matched_and_scored_with_ap(small_pipeline, predicted, tmp_path):
    path, n_dets = predicted
    m = run_eval(eval_config(), small_pipeline.prepared, tmp_path / "eval", predictions=path, ap=True)
    assert m["source"]["format"] == "predict"
    # every detection is a GT tight box: each takes its GT unless the untrained network's corners
    # fit no valid box (dropped and counted, its GT then missed); none is extra
    matching, dropped = m["matching"], sum(m["matching"]["n_invalid_detections"].values())
    assert matching["n_detections"] == n_dets and matching["n_matched"] + dropped == n_dets
    assert matching["n_matched"] == m["total"]["n"] > n_dets / 2 and matching["n_extra"] == 0
    assert m["total"]["n_missed"] == dropped
    ap = json.loads((tmp_path / "eval" / AP_FILE).read_text())
    assert ap["n_detections"] == n_dets - dropped and ap["total"]["AP3D"] is not None
    assert ap["omni3d"]["Omni3D"]["sources"]


def _oracle_lines(prepared, path, out):
    """predict's real lines with the GT's own corners and virtual depths in place of the network's,
    and one line marked invalid as predict marks a non-finite output."""
    s = read_samples(prepared, split="test")
    rows = {str(s.file_path[s.image_index[i]]): [] for i in range(len(s))}
    for i in range(len(s)):
        rows[str(s.file_path[s.image_index[i]])].append(i)
    lb = s.letterbox.astype(np.float64)
    corners_px = (s.corners_norm.astype(np.float64) * s.letterbox_px - lb[:, None, 1:3]) / lb[:, None, 0:1]
    lines = [json.loads(line) for line in path.read_text().splitlines()]
    for line in lines:
        i = min(rows[line["file_name"]], key=lambda r: np.abs(s.box_px[r] - line["box_px"]).max())
        H, fy = float(s.height[s.image_index[i]]), float(s.K[i][1, 1])
        line["corners_px"] = corners_px[i].tolist()
        line["depths_virtual"] = (s.depth_m[i].astype(np.float64) * H / fy).tolist()
    extra = {**lines[0], "valid": False, "corners_px": None, "depths_virtual": None, "score": 0.99}
    out.write_text("".join(json.dumps(x) + "\n" for x in [*lines, extra]))
    return out


def test_lines_with_the_gt_corners_score_as_the_gt(small_pipeline, predicted, tmp_path):
    path = _oracle_lines(small_pipeline.prepared, predicted[0], tmp_path / "predictions.jsonl")
    # predict's category ids are the detector's dataset ids: a Cube R-CNN category_meta.json nearby is not theirs
    (tmp_path / "category_meta.json").write_text(json.dumps({"thing_classes": ["chair"]}))
    # the lines are the GT prepare kept: against that subset (by name) they are every GT, AP3D@50 100
    m = run_eval(eval_config(ap_ground_truth="prepared"), small_pipeline.prepared, tmp_path / "eval", predictions=path,
                 ap=True)
    total = m["total"]
    assert total["n_missed"] == 0 and m["matching"]["n_invalid_detections"]["non_finite"] == 1
    assert total["iou3d"] == pytest.approx(1.0, abs=1e-4) and total["nhd"] == pytest.approx(0.0, abs=1e-4)
    assert total["pag_uv_px512"] == pytest.approx(0.0, abs=1e-3) and total["pag_d_pct"] == pytest.approx(0, abs=1e-3)
    ap = json.loads((tmp_path / "eval" / AP_FILE).read_text())
    assert ap["total"]["AP3D@50"] == pytest.approx(100.0)


def test_bad_predict_lines_are_one_line(small_pipeline, predicted, tmp_path, capsys):
    first = json.loads(predicted[0].read_text().splitlines()[0])
    cases = {
        "no image of split 'test'": {**first, "file_name": "elsewhere/x.png", "image": "elsewhere/x.png",
                                     "image_id": None},
        "field 'width'": {**first, "width": first["width"] + 1},
        "field 'corners_px'": {**first, "corners_px": [[1.0, 2.0]] * 7},
        "field 'category_id'": {**first, "category_id": "car"},
        "not a line of moca3d predict": {"ann_id": 1},
    }
    for k, (expected, record) in enumerate(cases.items()):
        bad = tmp_path / f"bad{k}.jsonl"
        bad.write_text(json.dumps(first) + "\n" + json.dumps(record) + "\n")
        out = tmp_path / f"e{k}"
        rc = main(["eval", "--predictions", str(bad), "--prepared", str(small_pipeline.prepared), "--out", str(out),
                   "--ap"])
        err = capsys.readouterr().err.strip()
        assert rc == 1 and len(err.splitlines()) == 1 and f"{bad}: line 2" in err and expected in err, err
        assert not out.exists()
