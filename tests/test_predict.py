"""`moca3d predict`: the assumed camera, the command end to end with a tiny random model and backbone written
in their real formats, and bad inputs (the decoding itself: tests/test_postprocess.py)."""

import json

import cv2
import numpy as np
import pytest
import torch
from recipes import model_config

from moca3d_cli.artifacts import chain, read_manifest
from moca3d_cli.cli import main
from moca3d_cli.data.features import FeatureReader
from moca3d_cli.data.images import load_image_rgb, to_model_input
from moca3d_cli.data.samples import read_samples
from moca3d_cli.geometry import letterbox
from moca3d_cli.model import build_model, load_model, save_checkpoint
from moca3d_cli.model.backbone import load_backbone
from moca3d_cli.predictor import camera


def test_assumed_camera_is_the_virtual_one():
    K, assumed = camera(None, 1242, 375)
    assert assumed and K[0, 0] == K[1, 1] == 375 and (K[0, 2], K[1, 2]) == (621, 187.5)
    given = np.diag([700.0, 700.0, 1.0])
    assert camera(given, 10, 10) == (given, False)


@pytest.fixture(scope="module")
def tiny_model(small_pipeline, tmp_path_factory):
    cfg = model_config(feature_channels=small_pipeline.channels, d_model=32, nhead=2, encoder_layers=1,
                       decoder_layers=1, dim_feedforward=64)
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("predict") / "tiny.safetensors", build_model(cfg).eval(), cfg)


def _test_image(p):
    """A test-split image with its boxes and K."""
    s = read_samples(p.prepared, split="test")
    i = int(np.argmax(np.bincount(s.image_index)))
    rows = np.flatnonzero(s.image_index == i)
    return s.image_path(rows[0]), s.box_px[rows].astype(np.float64), s.K[rows[0]].astype(np.float64), i, s


def test_predict_end_to_end(small_pipeline, tiny_model, tmp_path, capsys):
    p = small_pipeline
    image, boxes, K, image_index, samples = _test_image(p)
    out = tmp_path / "pred"
    args = ["predict", str(image), "--checkpoint", str(tiny_model), "--backbone", str(p.backbone), "--out", str(out),
            "--K", ",".join(str(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2])), "--heatmaps", "--control",
            "--device", "cpu"]
    for b in boxes:
        args += ["--box", ",".join(f"{v:.3f}" for v in b)]
    assert main(args) == 0
    for name in ("predictions.json", "overlay.png", "heatmaps.png", "manifest.json", "control/control.json",
                 "control/edges.png", "control/depth.png", "control/edges_0.png", "control/depth_0.png"):
        assert (out / name).is_file(), name
    pred = json.loads((out / "predictions.json").read_text())
    rgb = load_image_rgb(image)
    H, W = rgb.shape[:2]
    assert (pred["width"], pred["height"]) == (W, H) and pred["camera"]["assumed"] is False
    np.testing.assert_allclose(pred["camera"]["K"], K, rtol=1e-6)
    assert len(pred["objects"]) == len(boxes)
    for obj in pred["objects"]:
        for key, shape in (("corners_px", (8, 2)), ("depths_virtual", (8,)), ("depths_m", (8,)),
                           ("corners_cam_m", (8, 3)), ("edges", (12, 2))):
            assert np.asarray(obj[key]).shape == shape and np.isfinite(obj[key]).all(), key
        cub = obj["cuboid"]
        assert np.asarray(cub["corners_cam_m"]).shape == (8, 3) and sorted(cub["vertex_to_corner"]) == list(range(8))
        assert np.asarray(cub["R_cam"]).shape == (3, 3) and len(cub["dimensions_m"]) == 3
        np.testing.assert_allclose(np.linalg.det(cub["R_cam"]), 1.0, atol=1e-5)

    # One backbone pass on the letterboxed image, the same pixels cache-features saw; corners come back
    # in original pixels through the same letterbox.
    lb = letterbox(W, H, read_samples(p.prepared).letterbox_px)
    net = load_backbone(p.backbone, "cpu", "auto")
    feats = net.features(to_model_input(rgb, lb, net.family)[None])
    cached = torch.from_numpy(FeatureReader(p.features)[image_index].astype(np.float32))
    torch.testing.assert_close(feats[0], cached, atol=2e-2, rtol=1e-2)
    model = load_model(tiny_model)
    n = len(boxes)
    box_norm = torch.tensor(lb.to_norm(boxes.reshape(-1, 2, 2)).reshape(-1, 4), dtype=torch.float32)
    with torch.inference_mode():
        raw = model(feats.expand(n, -1, -1, -1), box_norm, torch.from_numpy(lb.padding_mask())[None].expand(n, -1, -1))
    expected = lb.from_letterbox_px(raw["corners_px"].numpy())
    np.testing.assert_allclose([o["corners_px"] for o in pred["objects"]], expected, atol=2e-3)
    np.testing.assert_allclose([o["depths_m"] for o in pred["objects"]],
                               raw["depths_virtual"].numpy() * K[1, 1] / H, rtol=1e-3)

    overlay = cv2.imread(str(out / "overlay.png"))
    assert overlay.shape == (H, W, 3) and (overlay != rgb[..., ::-1]).any()
    control = json.loads((out / "control" / "control.json").read_text())
    assert control["format"] == "moca3d-control-1" and len(control["objects"]) == n
    edges = cv2.imread(str(out / "control" / "edges.png"), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(out / "control" / "depth.png"), cv2.IMREAD_UNCHANGED)
    assert edges.shape == depth.shape == (H, W) and edges.dtype == np.uint8 and depth.dtype == np.uint16
    assert ((edges > 0) == (depth > 0)).mean() > 0.99
    z = depth[depth > 0] / 256.0
    all_depths = np.concatenate([o["depths_m"] for o in pred["objects"]])
    assert z.min() >= all_depths.min() - 0.01 and z.max() <= all_depths.max() + 0.01

    manifest = read_manifest(out, "predict")
    assert {i["role"] for i in manifest["inputs"]} == {"image", "checkpoint", "backbone"}
    assert all(r["state"] in ("complete", "fresh") for r in chain(out))
    capsys.readouterr()


def test_predict_without_K_and_boxes_file(small_pipeline, tiny_model, tmp_path):
    p = small_pipeline
    image, boxes, _, _, _ = _test_image(p)
    boxes_file = tmp_path / "boxes.json"
    boxes_file.write_text(json.dumps([{"box": boxes[0].tolist(), "id": "car-1"}]))
    out = tmp_path / "pred"
    assert main(["predict", str(image), "--boxes", str(boxes_file), "--checkpoint", str(tiny_model), "--backbone",
                 str(p.backbone), "--out", str(out), "--quiet"]) == 0
    pred = json.loads((out / "predictions.json").read_text())
    H = pred["height"]
    assert pred["camera"]["assumed"] is True and pred["camera"]["K"][1][1] == H
    obj = pred["objects"][0]
    assert obj["id"] == "car-1"
    # With the virtual camera (f = H) metric depth is the virtual depth.
    np.testing.assert_allclose(obj["depths_m"], obj["depths_virtual"], rtol=1e-6)
    assert not (out / "heatmaps.png").exists() and not (out / "control").exists()


def _bad_cases(p, tiny, image, tmp):
    text = tmp / "notimage.jpg"
    text.write_text("hello")
    broken_boxes = tmp / "boxes.json"
    broken_boxes.write_text('[[1, 2, 3]]')
    W, H = cv2.imread(str(image)).shape[1::-1]
    ok = ["--box", f"{W * 0.2:.1f},{H * 0.2:.1f},{W * 0.6:.1f},{H * 0.6:.1f}"]
    return {
        "unreadable image": ([str(text)] + ok, "not a decodable image"),
        "missing image": ([str(tmp / "nope.png")] + ok, "cannot read image"),
        "empty box": ([str(image), "--box", "50,40,50,90"], "empty"),
        "box not 4 numbers": ([str(image), "--box", "1,2,3"], "--box"),
        "no box": ([str(image)], "no box given"),
        "bad boxes file": ([str(image), "--boxes", str(broken_boxes)], "box 0"),
        "K three numbers": ([str(image)] + ok + ["--K", "500,500,320"], "--K"),
        "K negative": ([str(image)] + ok + ["--K", "500,-500,320,240"], "positive"),
        "backbone as checkpoint": ([str(image)] + ok + ["--checkpoint", str(p.backbone)], "conv1x1"),
        "checkpoint as backbone": ([str(image)] + ok + ["--backbone", str(tiny)], "cls_token"),
    }


def test_boxes_past_the_edge_clipped_outside_dropped_and_none_at_all(small_pipeline, tiny_model, tmp_path):
    """The input contract on the command line: what the API and serve do with the same boxes."""
    p = small_pipeline
    image = _test_image(p)[0]
    W, H = cv2.imread(str(image)).shape[1::-1]
    common = ["--checkpoint", str(tiny_model), "--backbone", str(p.backbone), "--device", "cpu", "--quiet"]
    out = tmp_path / "edge"
    assert main(["predict", str(image), "--box", f"-3,10,{W + 5},{H - 1}", "--box", f"{W + 1},5,{W + 40},50",
                 "--box", "10,10,60,60", "--out", str(out)] + common) == 0
    pred = json.loads((out / "predictions.json").read_text())
    assert [o["index"] for o in pred["objects"]] == [0, 2] and pred["dropped_outside"] == 1
    assert [o["clipped"] for o in pred["objects"]] == [True, False]
    assert pred["objects"][0]["box_px"] == [0, 10, W, H - 1]
    stats = json.loads((out / "manifest.json").read_text())["stats"]
    assert stats["clipped"] == 1 and stats["dropped_outside"] == 1
    empty = tmp_path / "none.json"
    empty.write_text("[]")
    assert main(["predict", str(image), "--boxes", str(empty), "--out", str(tmp_path / "empty")] + common) == 0
    assert json.loads((tmp_path / "empty" / "predictions.json").read_text())["objects"] == []
    assert cv2.imread(str(tmp_path / "empty" / "overlay.png")).shape[:2] == (H, W)


@pytest.mark.parametrize("case", ["unreadable image", "missing image", "empty box",
                                  "box not 4 numbers", "no box", "bad boxes file", "K three numbers", "K negative",
                                  "backbone as checkpoint", "checkpoint as backbone"])
def test_bad_input_one_line_exit_1(small_pipeline, tiny_model, tmp_path, capsys, case):
    p = small_pipeline
    image = _test_image(p)[0]
    args, needle = _bad_cases(p, tiny_model, image, tmp_path)[case]
    defaults = {"--checkpoint": str(tiny_model), "--backbone": str(p.backbone)}
    for flag, value in defaults.items():
        if flag not in args:
            args += [flag, value]
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["predict"] + args + ["--out", str(out), "--device", "cpu"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and needle in err[0], err
    assert not out.exists()
    assert not [q for q in tmp_path.iterdir() if q.name.startswith(".out")]


def test_batch_size_help_says_what_predict_does(capsys):
    """predict --batch-size said "null there: 1 on CPU, 16 on CUDA" (cache-features' rule); the recipe has 8."""
    def help_text(command: str) -> str:
        assert main([command, "--help"]) == 0
        return " ".join(capsys.readouterr().out.replace("\u2502", " ").split())       # Rich's box sides out

    text = help_text("predict")
    assert "predict.batch_size" in text and "null there" not in text
    assert "null there: 1 on CPU" in help_text("cache-features")
