"""The Python API's surface: a light package import, and its input errors as MocaErrors naming what is wrong."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from recipes import model_config

from moca3d_cli import BoxResult, Predictor
from moca3d_cli.errors import MocaError
from moca3d_cli.model import build_model, save_checkpoint
from moca3d_cli.model.backbone import make_random_original_checkpoint

ROOT = Path(__file__).resolve().parents[1]


def test_package_import_and_help_stay_free_of_torch():
    code = ("import sys, moca3d_cli; from moca3d_cli.cli import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "assert 'torch' not in sys.modules, 'torch imported'\n"
            "from moca3d_cli import Predictor\nassert 'torch' in sys.modules\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, capture_output=True,
                   env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})


@pytest.fixture(scope="module")
def predictor(tmp_path_factory, one_thread):
    root = tmp_path_factory.mktemp("api")
    cfg = model_config(feature_channels=32, d_model=32, nhead=2, encoder_layers=1, decoder_layers=1,
                       dim_feedforward=64)
    torch.manual_seed(0)
    ckpt = save_checkpoint(root / "tiny.safetensors", build_model(cfg).eval(), cfg)
    backbone = make_random_original_checkpoint(root / "b.pth", embed_dim=32, depth=1, num_heads=2)
    return Predictor.from_files(ckpt, backbone, device="cpu", batch_size=2)


def test_results_and_input_errors(predictor):
    rgb = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    boxes = np.array([[10, 20, 80, 100], [90, 10, 150, 60]], dtype=float)
    results = predictor(rgb, boxes)
    assert len(results) == 2 and all(isinstance(r, BoxResult) and r.valid and r.K_assumed for r in results)
    r = results[0]
    assert r.corners_px.shape == (8, 2) and r.depths_m.shape == (8,) and r.corners_cam.shape == (8, 3)
    assert r.cuboid.R_cam.shape == (3, 3) and r.cuboid.dimensions_m.shape == (3,)
    np.testing.assert_allclose(r.K, [[120, 0, 80], [0, 120, 60], [0, 0, 1]])
    # Gray and 16-bit arrays of the same picture are the same picture.
    gray = rgb.mean(axis=2).astype(np.uint8)
    np.testing.assert_allclose(predictor(gray, boxes[:1])[0].corners_px,
                               predictor(gray.astype(np.uint16) * 257, boxes[:1])[0].corners_px)
    # Three pictures with batch_size 2: two backbone passes, the same answers as one at a time.
    many = predictor.batch([rgb, rgb[::-1].copy(), rgb], [boxes, boxes[:1], boxes[1:]])
    assert [len(x) for x in many] == [2, 1, 1]
    np.testing.assert_allclose(many[2][0].corners_px, results[1].corners_px, rtol=1e-5)
    cases = [
        (lambda: predictor(rgb, [[10, 20, 80]]), "(N, 4)"),
        (lambda: predictor(rgb, [[10, 20, 200, 100]]), "outside the 160x120 image"),
        (lambda: predictor(rgb, []), "no box given"),
        (lambda: predictor(rgb[..., :2], boxes), "shape"),
        (lambda: predictor(rgb, boxes, K=np.eye(2)), "3x3"),
        (lambda: predictor(rgb, boxes, K=[[1e9, 0, 80], [0, 1e9, 60], [0, 0, 1]]), "focal length"),
        (lambda: predictor.batch([rgb, rgb], [boxes]), "one per image"),
        (lambda: predictor("/no/such/picture.jpg", boxes), "cannot read image"),
    ]
    for call, needle in cases:
        with pytest.raises(MocaError) as info:
            call()
        assert needle in str(info.value), (needle, str(info.value))
