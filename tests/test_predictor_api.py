"""The Python API's surface: a light package import, and its input errors as MocaErrors naming what is wrong."""

import json
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from recipes import model_config

from moca3d_cli import BoxResult, Predictor
from moca3d_cli.errors import MocaError
from moca3d_cli.model import build_model, save_checkpoint
from moca3d_cli.model.random_backbone import make_random_original_checkpoint

ROOT = Path(__file__).resolve().parents[1]


def test_package_import_and_help_stay_free_of_torch():
    code = ("import sys, moca3d_cli; from moca3d_cli.cli import main\n"
            "try:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "assert 'torch' not in sys.modules, 'torch imported'\n"
            "from moca3d_cli import Predictor\nassert 'torch' in sys.modules\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, capture_output=True,
                   env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})


def test_an_original_pth_backbone_loads_without_transformers(tmp_path):
    """transformers costs seconds of import; only a Hugging Face folder needs it."""
    cfg = model_config(feature_channels=32, d_model=32, nhead=2, encoder_layers=1, decoder_layers=1,
                       dim_feedforward=64)
    ckpt = save_checkpoint(tmp_path / "tiny.safetensors", build_model(cfg).eval(), cfg)
    backbone = make_random_original_checkpoint(tmp_path / "b.pth", embed_dim=32, depth=1, num_heads=2)
    code = ("import sys, numpy as np\nfrom moca3d_cli import Predictor\n"
            f"p = Predictor.from_files({str(ckpt)!r}, {str(backbone)!r}, device='cpu', threads=1)\n"
            "r = p(np.zeros((64, 80, 3), np.uint8), [[10, 10, 50, 40]], color='rgb')\n"
            "assert r[0].valid\nassert 'transformers' not in sys.modules, 'transformers imported'\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, env={"PYTHONPATH": str(ROOT),
                                                                          "PATH": "/usr/bin:/bin"})


@pytest.fixture(scope="module")
def predictor(tmp_path_factory, one_thread):
    root = tmp_path_factory.mktemp("api")
    cfg = model_config(feature_channels=32, d_model=32, nhead=2, encoder_layers=1, decoder_layers=1,
                       dim_feedforward=64)
    torch.manual_seed(0)
    ckpt = save_checkpoint(root / "tiny.safetensors", build_model(cfg).eval(), cfg)
    backbone = make_random_original_checkpoint(root / "b.pth", embed_dim=32, depth=1, num_heads=2)
    return Predictor.from_files(ckpt, backbone, device="cpu", batch_size=2, threads=1)


def test_results_and_input_errors(predictor):
    rgb = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    boxes = np.array([[10, 20, 80, 100], [90, 10, 150, 60]], dtype=float)
    results = predictor(rgb, boxes, color="rgb")
    assert len(results) == 2 and all(isinstance(r, BoxResult) and r.valid and r.K_assumed for r in results)
    r = results[0]
    assert r.corners_px.shape == (8, 2) and r.depths_m.shape == (8,) and r.corners_cam_m.shape == (8, 3)
    assert r.cuboid.R_cam.shape == (3, 3) and r.cuboid.dimensions_m.shape == (3,)
    np.testing.assert_allclose(r.K, [[120, 0, 80], [0, 120, 60], [0, 0, 1]])
    # Gray and 16-bit arrays of the same picture are the same picture.
    gray = rgb.mean(axis=2).astype(np.uint8)
    np.testing.assert_allclose(predictor(gray, boxes[:1])[0].corners_px,
                               predictor(gray.astype(np.uint16) * 257, boxes[:1])[0].corners_px)
    # Three pictures with batch_size 2: two backbone passes, the same answers as one at a time.
    many = predictor.batch([rgb, rgb[::-1].copy(), rgb], [boxes, boxes[:1], boxes[1:]], color="rgb")
    assert [len(x) for x in many] == [2, 1, 1]
    np.testing.assert_allclose(many[2][0].corners_px, results[1].corners_px, rtol=1e-5)
    cases = [
        (lambda: predictor(rgb, [[10, 20, 80]], color="rgb"), "(N, 4)"),
        (lambda: predictor(rgb, [[80, 20, 10, 100]], color="rgb"), "box 0 (80,20,10,100): empty"),
        (lambda: predictor(rgb[..., :2], boxes), "shape"),
        (lambda: predictor(rgb, boxes, K=np.eye(2), color="rgb"), "3x3"),
        (lambda: predictor(rgb, boxes, K=[[1e9, 0, 80], [0, 1e9, 60], [0, 0, 1]], color="rgb"), "focal length"),
        (lambda: predictor.batch([rgb, rgb], [boxes]), "one per image"),
        (lambda: predictor("/no/such/picture.jpg", boxes), "cannot read image"),
        (lambda: predictor(rgb, boxes), "needs color='rgb' or color='bgr'"),
        (lambda: predictor(rgb, boxes, color="RGB"), "color='RGB': use 'rgb' or 'bgr'"),
    ]
    for call, needle in cases:
        with pytest.raises(MocaError) as info:
            call()
        assert needle in str(info.value), (needle, str(info.value))


def test_float_pixels_outside_0_1_are_refused_naming_dtype_and_range(predictor):
    """A float picture in 0..255 (or 0..2, or negative) was taken silently and clipped to white: wrong corners."""
    rgb = np.random.default_rng(1).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    box = [[10, 20, 80, 100]]
    expected = predictor(rgb, box, color="rgb")[0].corners_px
    np.testing.assert_allclose(predictor(rgb / 255.0, box, color="rgb")[0].corners_px, expected, rtol=1e-6)
    # A resize's overshoot by less than half a level rounds into range: taken.
    assert predictor((rgb / 255.0).astype(np.float32) + 1e-3, box, color="rgb")[0].valid
    for bad, needle in ((rgb.astype(np.float32), "float32 pixels range 0 .. 254; a float image must lie in [0, 1] "
                                                 "(divide by 255"),
                        (rgb / 127.5, "a float image must lie in [0, 1]"),
                        (rgb / 127.5 - 1.0, "pixels range -1 .. "),
                        (rgb.astype(np.int32), "pixel type int32 not supported")):
        with pytest.raises(MocaError) as info:
            predictor(bad, box, color="rgb")
        assert needle in str(info.value), str(info.value)
    with pytest.raises(MocaError, match=r"^image 1: float64 pixels range"):
        predictor.batch([rgb, rgb * 1.0], [box, box], color="rgb")


def test_pil_images_need_no_color_and_errors_name_the_image_once(predictor):
    from PIL import Image

    rgb = np.random.default_rng(2).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    box = [[10, 20, 80, 100]]
    expected = predictor(rgb, box, color="rgb")[0].corners_px
    np.testing.assert_allclose(predictor(Image.fromarray(rgb), box)[0].corners_px, expected, rtol=1e-6)
    np.testing.assert_allclose(predictor(Image.fromarray(rgb).convert("RGBA"), box)[0].corners_px, expected,
                               rtol=1e-6)
    with pytest.raises(MocaError) as info:
        predictor.batch([rgb, rgb], [box, [[10, 20, 80]]], color="rgb")
    assert str(info.value).startswith("boxes of image 1: expected an (N, 4)") and "image image" not in str(info.value)
    with pytest.raises(MocaError) as info:
        predictor(rgb, box)
    assert "cv2" not in str(info.value) and "color='rgb' or color='bgr'" in str(info.value)


def test_zero_boxes_give_an_empty_result_and_batch_keeps_the_other_images(predictor):
    rgb = np.random.default_rng(4).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    box = [[10, 20, 80, 100]]
    assert predictor(rgb, [], color="rgb") == [] and predictor(rgb, np.zeros((0, 4)), color="rgb") == []
    many = predictor.batch([rgb, rgb, rgb], [box, [], box], color="rgb")
    assert [len(x) for x in many] == [1, 0, 1]
    np.testing.assert_allclose(many[2][0].corners_px, predictor(rgb, box, color="rgb")[0].corners_px, rtol=1e-5)


def test_boxes_past_the_edge_are_clipped_and_flagged_outside_dropped_and_counted(predictor):
    rgb = np.random.default_rng(5).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    inside, over = [10, 20, 80, 100], [-1, 20, 161, 100]
    results = predictor(rgb, [over, [170, 10, 200, 50], inside, [10, -40, 50, 0]], color="rgb")
    assert [r.index for r in results] == [0, 2] and results.dropped_outside == 2
    assert [r.clipped for r in results] == [True, False]
    np.testing.assert_array_equal(results[0].box_px, [0, 20, 160, 100])
    clipped_given = predictor(rgb, [[0, 20, 160, 100]], color="rgb")[0]
    np.testing.assert_allclose(results[0].corners_px, clipped_given.corners_px, rtol=1e-6)
    assert results[0].to_dict()["clipped"] is True and results[1].to_dict()["clipped"] is False


def _readme_python() -> str:
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)
    example = [b for b in blocks if "Predictor" in b]
    assert len(example) == 1, "README.md: one Python block with the Predictor example"
    return example[0]


def test_readme_example_runs_as_written(tmp_path, monkeypatch, capsys, one_thread):
    """The README's Python block, executed unchanged in an empty folder: the model, backbone and picture are
    the package's own, and the overlay goes where it says, into the current folder (and nothing else)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    scope: dict = {}
    exec(compile(_readme_python(), "README.md", "exec"), scope)
    printed = capsys.readouterr().out
    assert printed.count("(8, 2)") == 3 and "True" in printed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["overlay.png"]
    assert [len(r) for r in scope["per_image"]] == [3, 1]
    first = scope["per_image"][0][0]
    assert first.K_assumed is False and first.corners_cam_m.shape == (8, 3)
    np.testing.assert_allclose(first.K, np.array(scope["K"], dtype=float))
    # The BGR array, said to be BGR, is the picture the path gave: the same corners.
    path_results = scope["predictor"](scope["image"], scope["boxes"])
    for a, b in zip(scope["results"], path_results, strict=True):
        np.testing.assert_allclose(a.corners_px, b.corners_px, rtol=1e-5, atol=1e-4)
    # Same picture and box, assumed vs given camera: identical pixels, depths scaled by f_y / H.
    np.testing.assert_allclose(first.corners_px, path_results[0].corners_px, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(first.depths_m, path_results[0].depths_m * 537.5 / 530, rtol=1e-5)
    overlay = cv2.imread(str(tmp_path / "overlay.png"))
    assert overlay.shape == (530, 730, 3)


def test_bgr_arrays_to_dict_and_draw(predictor):
    rgb = np.random.default_rng(3).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    boxes = [[10, 20, 80, 100], [90, 10, 150, 60]]
    as_rgb = predictor(rgb, boxes, color="rgb")
    as_bgr = predictor(np.ascontiguousarray(rgb[..., ::-1]), boxes, color="bgr")
    for a, b in zip(as_rgb, as_bgr, strict=True):
        np.testing.assert_allclose(a.corners_px, b.corners_px, rtol=1e-6)
    taken_as_rgb = predictor(np.ascontiguousarray(rgb[..., ::-1]), boxes, color="rgb")
    assert not np.allclose(taken_as_rgb[0].corners_px, as_rgb[0].corners_px, atol=1e-3)   # the colour matters
    # to_dict: JSON-ready, with the files' names; full precision unless digits are asked for.
    d = as_rgb[0].to_dict()
    assert json.loads(json.dumps(d, allow_nan=False)) == d
    assert {"box_px", "corners_px", "depths_m", "depths_virtual", "corners_cam_m", "edges", "cuboid", "valid"} <= set(d)
    assert set(d["cuboid"]) == {"vertex_to_corner", "corners_cam_m", "corners_px", "center_cam_m", "dimensions_m",
                                "R_cam"}
    np.testing.assert_array_equal(d["cuboid"]["center_cam_m"], as_rgb[0].cuboid.center_cam_m)
    assert as_rgb[0].to_dict(3)["corners_px"][0][0] == round(float(as_rgb[0].corners_px[0, 0]), 3)
    # draw: the picture in its own channel order, changed where the boxes are, untouched far from them.
    drawn = predictor.draw(rgb, as_rgb, color="rgb")
    drawn_bgr = predictor.draw(np.ascontiguousarray(rgb[..., ::-1]), as_bgr, color="bgr")
    np.testing.assert_array_equal(drawn_bgr[..., ::-1], drawn)
    assert drawn.shape == rgb.shape and (drawn != rgb).any()
    with pytest.raises(MocaError, match="needs color="):
        predictor.draw(rgb, as_rgb)


def test_threads_default_to_the_clis_choice(predictor, monkeypatch):
    import moca3d_cli.devices as devices

    assert predictor.threads == 1 and torch.get_num_threads() == 1          # threads=1 as asked
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(devices, "free_cores", lambda: 2)                   # what the CLI would find free
    try:
        again = Predictor(predictor.model, predictor.backbone, predictor.device)
        assert again.threads == 2 and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(1)


def test_threads_never_exceed_the_free_cores(predictor, monkeypatch, capsys):
    """threads=2 on a 2-core machine with one core busy took 9x one thread's time: an OpenMP team on a busy
    core stalls at every barrier. Asked for more than the free cores, the Predictor takes the free cores."""
    import moca3d_cli.devices as devices
    from moca3d_cli import console

    monkeypatch.setitem(console._state, "quiet", False)      # an earlier test's --quiet
    monkeypatch.setattr(devices, "free_cores", lambda: 1)
    try:
        again = Predictor(predictor.model, predictor.backbone, predictor.device, threads=4)
        assert again.threads == 1 and torch.get_num_threads() == 1
        assert "threads=4: 1 core(s) free" in capsys.readouterr().out
        monkeypatch.setattr(devices, "free_cores", lambda: 3)
        assert Predictor(predictor.model, predictor.backbone, predictor.device, threads=2).threads == 2
    finally:
        torch.set_num_threads(1)


def test_a_missing_checkpoint_is_the_first_error(tmp_path, monkeypatch):
    """Not a backbone download (the Hub id names a repository that no cache holds, offline)."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "cache"))
    with pytest.raises(MocaError) as info:
        Predictor.from_files(tmp_path / "moca3d.safetensors", "facebook/dinov3-vitl16-pretrain-lvd1689m")
    assert "moca3d.safetensors: checkpoint not found" in str(info.value)


def test_pixels_are_cache_features_inputs_with_or_without_a_letterbox_made_ahead(predictor):
    """Batched normalisation, from a letterbox made here or on a reading thread, gives cache-features' inputs."""
    from moca3d_cli.data.images import to_model_input
    from moca3d_cli.geometry import letterbox

    rng = np.random.default_rng(3)
    images = [rng.integers(0, 256, (120, 160, 3), dtype=np.uint8), rng.integers(0, 256, (300, 90, 3), dtype=np.uint8)]
    items = [predictor.prepare(im, [[5, 5, 40, 40]], color="rgb") for im in images]
    ahead = [predictor.prepare(im, [[5, 5, 40, 40]], color="rgb", boxed=predictor.letterbox_photo(it.photo))
             for im, it in zip(images, items, strict=True)]
    expected = torch.stack([to_model_input(im, letterbox(im.shape[1], im.shape[0], predictor.input_size),
                                           predictor.backbone.family)
                            for im in images])
    assert torch.equal(predictor.pixels(items), expected)
    assert torch.equal(predictor.pixels(ahead), expected)
