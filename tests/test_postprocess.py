"""The one post-processor (model/postprocess.py): perfect network outputs decode to the annotation; one checkpoint
and one image give the same corners in original pixels through validation's path, eval, predict (the API and
the CLI) and serve; a MoCA3D-Cube checkpoint predicts its own box through the API, the CLI and serve."""

import json

import h5py
import numpy as np
import pytest
import torch
from recipes import eval_config, model_config, section
from test_predict_many import tiny_checkpoint
from test_serve import Server

from moca3d_cli import Predictor, draw
from moca3d_cli.cli import main
from moca3d_cli.config.model import CubeConfig
from moca3d_cli.data.dataset import FeatureSamples
from moca3d_cli.data.features import FeatureReader
from moca3d_cli.data.samples import read_samples
from moca3d_cli.data.synth_scenes import cuboid_corners, rotation
from moca3d_cli.geometry import box3d_iou, cuboid_pose, from_letterbox_rows, letterbox, project
from moca3d_cli.inference import run_batch
from moca3d_cli.model import MoCA3DCube, build_model, load_network, postprocess, save_checkpoint
from moca3d_cli.serve.client import Client
from moca3d_cli.stages.eval.evaluate import run_eval
from moca3d_cli.stages.train.plan import loader

# How far the same corner may come out of two paths, in original pixels. The network runs in float32 on other
# batches (validation's, eval's, the server's gathered requests, predict's image-context pass) and on other
# features (cache-features stores the backbone's float16-rounded, predict and serve run it on the picture):
# each moves a corner of this tiny random network by about 1e-4 px. predictions.json rounds to 1e-3 px.
SAME_PX = 2e-3


def test_perfect_outputs_decode_to_the_annotation(small_pipeline):
    """The letterbox-frame corners and virtual depths of the annotation itself decode to its projected corners,
    metric depths and 3D box, with each row's own letterbox and K."""
    s = read_samples(small_pipeline.prepared)
    rows = np.arange(0, len(s), max(1, len(s) // 12))
    height = s.height[s.image_index[rows]]
    outputs = {"corners_px": s.corners_norm[rows] * s.letterbox_px, "depths_virtual": s.depth_virtual[rows]}
    dec = postprocess(outputs, s.letterbox[rows], height, s.K[rows])
    for j, r in enumerate(rows):
        K = s.K[r].astype(np.float64)
        canonical_3d = s.bbox3d_cam[r][s.corner_order[r]].astype(np.float64)
        np.testing.assert_allclose(dec["corners_px"][j], project(canonical_3d, K), atol=2e-2)
        np.testing.assert_allclose(dec["depths_m"][j], s.depth_m[r], rtol=1e-4)
        np.testing.assert_allclose(dec["corners_cam_m"][j], canonical_3d, atol=1e-3 * canonical_3d[:, 2].max())
        assert box3d_iou(dec["cuboid_cam_m"][j][None], s.bbox3d_cam[r][None].astype(np.float64))[0] > 0.99
        # The drawn topology is the annotation's: the same 12 edges between canonical corners.
        gt_edges = {frozenset(e) for e in draw.cuboid_edges(np.argsort(s.corner_order[r])).tolist()}
        assert {frozenset(e) for e in draw.cuboid_edges(dec["vertex_to_corner"][j]).tolist()} == gt_edges
        np.testing.assert_allclose(dec["cuboid_px"][j][dec["vertex_to_corner"][j].argsort()], dec["corners_px"][j],
                                   atol=0.05 * (s.box_px[r][2] - s.box_px[r][0]))
    assert dec["valid"].all()
    np.testing.assert_array_equal(dec["corners_letterbox_px"], outputs["corners_px"])
    # One image's letterbox, as predict holds it, is the rows' letterbox.
    i = s.image_index[rows[0]]
    lb = letterbox(s.width[i], s.height[i], s.letterbox_px)
    np.testing.assert_allclose(lb.row[:3], s.letterbox[rows[0]][:3], rtol=1e-6)


def test_a_box_that_is_not_finite_is_flagged_not_rectified():
    outputs = {"corners_px": np.full((2, 8, 2), 100.0), "depths_virtual": np.ones((2, 8))}
    outputs["corners_px"][1, 3, 0] = np.nan
    outputs["corners_px"][0] += np.random.default_rng(0).normal(size=(8, 2))
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    dec = postprocess(outputs, np.tile([0.8, 0.0, 64.0, 0.0], (2, 1)), np.full(2, 480), np.stack([K, K]))
    assert dec["valid"].tolist() == [True, False]
    assert np.isnan(dec["cuboid_cam_m"][1]).all() and dec["vertex_to_corner"][1].tolist() == list(range(8))
    assert np.isfinite(dec["cuboid_cam_m"][0]).all()


def test_cuboid_pose_inverts_omni3d_construction():
    center, dims = np.array([0.4, 1.2, 9.0]), np.array([1.8, 1.5, 4.3])
    R = rotation(0.7, 0.1, -0.05)
    c, d, rot = cuboid_pose(cuboid_corners(center, dims, R)[None])
    np.testing.assert_allclose(c[0], center, atol=1e-12)
    np.testing.assert_allclose(d[0], dims, atol=1e-12)
    np.testing.assert_allclose(rot[0], R, atol=1e-12)


def _one_image(p):
    """The eval split's image with the most annotations: its rows, path, boxes (original pixels) and K."""
    s = read_samples(p.prepared, split=eval_config().split)
    i = int(np.argmax(np.bincount(s.image_index)))
    rows = np.flatnonzero(s.image_index == i)
    return s, rows, s.image_path(rows[0]), s.box_px[rows].astype(np.float64), s.K[rows[0]].astype(np.float64)


def _cli_predict(image, boxes, K, checkpoint, backbone, out) -> dict:
    args = ["predict", str(image), "--checkpoint", str(checkpoint), "--backbone", str(backbone), "--out", str(out),
            "--K", ",".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2])), "--device", "cpu",
            "--quiet"]
    for b in boxes:
        args += ["--box", ",".join(repr(float(v)) for v in b)]
    assert main(args) == 0
    return json.loads((out / "predictions.json").read_text())


def _served(checkpoint, backbone, image, boxes, K, log) -> dict:
    server = Server(checkpoint, backbone, log=log)
    try:
        status, body = Client(server.url, timeout_s=60).predict(image.read_bytes(), boxes, K=K,
                                                                filename=image.name)
    finally:
        server.stop()
    assert status == 200, body
    return body


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, small_pipeline):
    return tiny_checkpoint(tmp_path_factory.mktemp("postprocess") / "tiny.safetensors", small_pipeline.channels)


def test_one_checkpoint_one_image_the_same_corners_everywhere(small_pipeline, checkpoint, tmp_path, one_thread):
    p = small_pipeline
    s, rows, image, boxes, K = _one_image(p)
    # validation's path: the val loader's items through inference.run_batch, what `_validate` scores
    model, device = load_network(checkpoint), torch.device("cpu")
    val = loader(FeatureSamples(s.select(rows), FeatureReader(p.features)), 4, list(range(len(rows))), 0, 0, device,
                 drop_last=False)
    with torch.inference_mode():
        validation = np.concatenate([run_batch(model, b, device)["corners_px"] for b in val])
    # eval: its predictions.h5, in the letterbox frame, back to the image's pixels with the rows' letterbox
    run_eval(eval_config(device="cpu", batch_size=16), p.prepared, tmp_path / "eval", checkpoint=checkpoint,
             features=p.features)
    with h5py.File(tmp_path / "eval" / "predictions.h5") as f:
        at = {int(a): k for k, a in enumerate(f["ann_id"][:])}
        evaluated = f["model/pred_corners_px512"][:][[at[int(a)] for a in s.ann_id[rows]]]
    evaluated = from_letterbox_rows(evaluated, s.letterbox[rows])
    # predict: the API, the CLI, and a real server, on the picture and the annotations' boxes
    api = np.stack([r.corners_px for r in Predictor.from_files(checkpoint, p.backbone, device="cpu")(image, boxes, K)])
    cli = np.array([o["corners_px"] for o in _cli_predict(image, boxes, K, checkpoint, p.backbone,
                                                           tmp_path / "pred")["objects"]])
    served = np.array([r["corners_px"] for r in _served(checkpoint, p.backbone, image, boxes, K,
                                                        tmp_path / "server.log")["results"]])

    assert api.shape == (len(rows), 8, 2) and np.isfinite(api).all()
    for name, corners in (("validation", validation), ("eval", evaluated), ("predict CLI", cli), ("serve", served)):
        np.testing.assert_allclose(corners, api, rtol=0, atol=SAME_PX, err_msg=name)


@pytest.fixture(scope="module")
def cube_checkpoint(tmp_path_factory, small_pipeline):
    cfg = model_config(feature_channels=small_pipeline.channels, d_model=32, nhead=2, encoder_layers=1,
                       decoder_layers=1, dim_feedforward=64)
    torch.manual_seed(0)
    model = MoCA3DCube(build_model(cfg), section("cube", CubeConfig, roi_channels=8, hidden=16)).eval()
    return save_checkpoint(tmp_path_factory.mktemp("postprocess_cube") / "cube.safetensors", model)


def _check_cube(box: dict, K: np.ndarray) -> None:
    corners = np.asarray(box["corners_cam_m"])
    assert corners.shape == (8, 3) and (corners[:, 2] > 0).all()
    np.testing.assert_allclose(box["corners_px"], project(corners, K), rtol=1e-6)
    np.testing.assert_allclose(box["center_cam_m"], corners.mean(axis=0), atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(box["R_cam"]), 1.0, atol=1e-5)
    assert np.isfinite(box["uncertainty"])


def test_a_cube_checkpoint_predicts_its_box_through_the_api_the_cli_and_serve(small_pipeline, cube_checkpoint,
                                                                             tmp_path, one_thread):
    p = small_pipeline
    _, _, image, boxes, K = _one_image(p)
    predictor = Predictor.from_files(cube_checkpoint, p.backbone, device="cpu")
    assert predictor.cube
    results = predictor(image, boxes, K)
    api = [r.to_dict()["cube"] for r in results]
    for box in api:
        _check_cube(box, K)
    # The head's box-by-box pass (image context once, boxes in chunks) is the network's forward, with K, the
    # letterbox row and H / f_y as eval's dataset items give them.
    item = predictor.prepare(image, boxes, K)
    feats = predictor.features(predictor.pixels([item]))
    n = len(boxes)
    per_box = [torch.tensor(np.repeat(a[None], n, axis=0), dtype=torch.float32)
               for a in (K, item.lb.row, np.array(item.lb.height / K[1, 1]))]
    with torch.inference_mode():
        forward = predictor.model(feats.expand(n, -1, -1, -1), torch.as_tensor(item.box_norm, dtype=torch.float32),
                                  torch.from_numpy(item.lb.padding_mask())[None].expand(n, -1, -1), *per_box)
    np.testing.assert_allclose([b["corners_cam_m"] for b in api], forward["cube_corners_m"].numpy(), rtol=1e-4,
                               atol=1e-5)

    cli = _cli_predict(image, boxes, K, cube_checkpoint, p.backbone, tmp_path / "pred")["objects"]
    served = _served(cube_checkpoint, p.backbone, image, boxes, K, tmp_path / "server.log")["results"]
    for want, line, answer in zip(api, cli, served, strict=True):
        _check_cube(answer["cube"], K)
        for key in ("corners_cam_m", "corners_px"):
            np.testing.assert_allclose(answer["cube"][key], want[key], rtol=1e-5, atol=SAME_PX)
            np.testing.assert_allclose(line["cube"][key], want[key], rtol=1e-5, atol=SAME_PX)
    # A plain MoCA3D checkpoint's answers have no such entry.
    assert "cube" not in Predictor(load_network(tiny_checkpoint(tmp_path / "plain.safetensors", p.channels)),
                                   predictor.backbone, predictor.device)(image, boxes, K)[0].to_dict()
