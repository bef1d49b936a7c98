"""Pictures as people see them: an EXIF-6 phone photo's boxes land on the displayed pixels, other colour
modes are converted, and very large pictures are decoded reduced with boxes still in full-size pixels."""

import json

import cv2
import numpy as np
import pytest
import torch
from PIL import Image
from recipes import model_config

from moca3d_cli import Predictor
from moca3d_cli.cli import main
from moca3d_cli.data.images import load_image_rgb, read_photo
from moca3d_cli.errors import MocaError
from moca3d_cli.inputs import as_rgb8
from moca3d_cli.model import build_model, save_checkpoint
from moca3d_cli.model.random_backbone import make_random_original_checkpoint

CHANNELS = 32


@pytest.fixture(scope="module")
def models(tmp_path_factory, one_thread):
    root = tmp_path_factory.mktemp("photos")
    cfg = model_config(feature_channels=CHANNELS, d_model=32, nhead=2, encoder_layers=1, decoder_layers=1,
                       dim_feedforward=64)
    torch.manual_seed(0)
    checkpoint = save_checkpoint(root / "tiny.safetensors", build_model(cfg).eval(), cfg)
    backbone = make_random_original_checkpoint(root / "dinov3_tiny.pth", embed_dim=CHANNELS, depth=1, num_heads=2)
    return checkpoint, backbone


def _scene(w: int = 480, h: int = 320) -> tuple[np.ndarray, list]:
    """An upright RGB picture with two distinctly coloured objects and their boxes (displayed pixels)."""
    rng = np.random.default_rng(0)
    img = (rng.integers(0, 40, (h, w, 3))).astype(np.uint8)
    boxes = [[60, 150, 200, 290], [300, 40, 420, 130]]
    img[150:290, 60:200] = (230, 40, 40)
    img[40:130, 300:420] = (40, 220, 60)
    return img, boxes


def _exif6_jpeg(path, upright: np.ndarray):
    """Store the picture turned a quarter counter-clockwise with EXIF orientation 6 ("turn 90° clockwise to view")."""
    im = Image.fromarray(np.ascontiguousarray(np.rot90(upright, k=1)))
    exif = im.getexif()
    exif[0x0112] = 6
    im.save(path, quality=95, exif=exif)
    return path


def test_exif6_photo_boxes_land_on_the_displayed_pixels(models, tmp_path, capsys):
    upright, boxes = _scene()
    path = _exif6_jpeg(tmp_path / "phone.jpg", upright)
    stored = load_image_rgb(path)                     # the Omni3D reader keeps the stored orientation
    assert stored.shape == (480, 320, 3)
    photo = read_photo(path)
    assert (photo.width, photo.height) == (480, 320) and photo.scale == 1.0
    np.testing.assert_array_equal(photo.rgb, np.rot90(stored, k=-1))
    # Each box covers its object in the displayed picture: red under box 0, green under box 1.
    (x1, y1, x2, y2), (u1, v1, u2, v2) = boxes
    red = photo.rgb[y1 + 5:y2 - 5, x1 + 5:x2 - 5].reshape(-1, 3).mean(axis=0)
    green = photo.rgb[v1 + 5:v2 - 5, u1 + 5:u2 - 5].reshape(-1, 3).mean(axis=0)
    assert red[0] > 200 > 60 > red[1] and green[1] > 200 > 60 > green[0], (red, green)

    checkpoint, backbone = models
    out = tmp_path / "pred"
    args = ["predict", str(path), "--checkpoint", str(checkpoint), "--backbone", str(backbone), "--device", "cpu",
            "--quiet"]
    for b in boxes:
        args += ["--box", ",".join(str(v) for v in b)]
    assert main(args + ["--out", str(out)]) == 0
    pred = json.loads((out / "predictions.json").read_text())
    assert (pred["width"], pred["height"]) == (480, 320)
    # The same as the API on the upright pixels.
    predictor = Predictor.from_files(checkpoint, backbone, device="cpu")
    expected = predictor(np.rot90(stored, k=-1), boxes, color="rgb")
    for obj, r in zip(pred["objects"], expected, strict=True):
        np.testing.assert_allclose(obj["corners_px"], r.corners_px, atol=1.001e-3)
    assert cv2.imread(str(out / "overlay.png")).shape == (320, 480, 3)

    # --ignore-exif: boxes refer to the stored 320 x 480 pixels, so box 1 (x from 300 to 420) is clipped.
    assert main(args + ["--out", str(tmp_path / "stored"), "--ignore-exif"]) == 0
    stored_pred = json.loads((tmp_path / "stored" / "predictions.json").read_text())
    assert [o["clipped"] for o in stored_pred["objects"]] == [False, True]
    assert stored_pred["objects"][1]["box_px"][2] == 320


def test_colour_modes_are_converted(tmp_path):
    gray = np.tile(np.arange(0, 256, 4, dtype=np.uint8), (8, 1))
    Image.fromarray(gray).save(tmp_path / "gray.png")
    gray16 = (gray.astype(np.uint16) * 257)
    cv2.imwrite(str(tmp_path / "gray16.png"), gray16)
    rgba = np.dstack([np.full((8, 64, 3), (10, 120, 200), np.uint8), np.zeros((8, 64), np.uint8)])
    Image.fromarray(rgba, "RGBA").save(tmp_path / "rgba.png")
    Image.fromarray(np.full((8, 64, 3), (200, 30, 90), np.uint8)).convert("CMYK").save(tmp_path / "cmyk.jpg",
                                                                                        quality=100)
    for name, expected, tol in (("gray.png", np.dstack([gray] * 3), 0), ("gray16.png", np.dstack([gray] * 3), 1),
                                ("rgba.png", rgba[..., :3], 0), ("cmyk.jpg", np.full((8, 64, 3), (200, 30, 90)), 6)):
        photo = read_photo(tmp_path / name)
        assert photo.rgb.dtype == np.uint8 and photo.rgb.shape == (8, 64, 3), name
        assert np.abs(photo.rgb.astype(int) - expected).max() <= tol, name
    # Arrays given to the API: gray, 16-bit, float and RGBA become 8-bit RGB the same way.
    assert as_rgb8(gray).shape == (8, 64, 3)
    np.testing.assert_array_equal(as_rgb8(gray16), np.dstack([gray] * 3))
    np.testing.assert_array_equal(as_rgb8(gray.astype(np.float32) / 255.0), np.dstack([gray] * 3))
    np.testing.assert_array_equal(as_rgb8(rgba), rgba[..., :3])
    with pytest.raises(MocaError, match="shape"):
        as_rgb8(np.zeros((4, 4, 2), np.uint8))


def test_large_picture_is_decoded_reduced(models, tmp_path):
    upright, boxes = _scene(1600, 1200)
    big = tmp_path / "big.jpg"
    Image.fromarray(upright).save(big, quality=95)
    photo = read_photo(big, max_side_px=500)
    # Decoded at 1/4 straight from the JPEG: the full size is known, the pixels held are the small ones.
    assert (photo.width, photo.height) == (1600, 1200) and photo.rgb.shape == (300, 400, 3) and photo.scale == 0.25
    turned = read_photo(_exif6_jpeg(tmp_path / "big6.jpg", upright), max_side_px=500)
    assert (turned.width, turned.height) == (1600, 1200) and turned.rgb.shape == (300, 400, 3)
    np.testing.assert_allclose(turned.rgb.astype(float).mean(), photo.rgb.astype(float).mean(), atol=1.0)

    checkpoint, backbone = models
    predictor = Predictor.from_files(checkpoint, backbone, device="cpu")
    near_edge = [[1200, 900, 1599, 1199]]          # only inside the full-size frame
    reduced = predictor(photo, near_edge)[0]
    full = predictor(read_photo(big), near_edge)[0]
    # Both in full-size pixels; the network saw nearly the same 512 letterbox either way.
    assert np.isfinite(reduced.corners_px).all()
    np.testing.assert_allclose(reduced.corners_px, full.corners_px, atol=0.02 * 1600)
    out = tmp_path / "pred"
    assert main(["predict", str(big), "--box", "1200,900,1599,1199", "--checkpoint", str(checkpoint), "--backbone",
                 str(backbone), "--out", str(out), "--device", "cpu", "--quiet", "predict.max_side_px=500"]) == 0
    pred = json.loads((out / "predictions.json").read_text())
    assert (pred["width"], pred["height"]) == (1600, 1200)
    np.testing.assert_allclose(pred["objects"][0]["corners_px"], reduced.corners_px, atol=1.001e-3)
