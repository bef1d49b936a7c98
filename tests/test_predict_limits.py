"""predict's memory follows the recipe's budget, not what a file claims (issue 23.1): header sizes before
decoding, file sizes before reading, boxes through the head in chunks, bad pictures skipped by name,
overlays named uniquely. Every picture here is small on disk whatever it declares."""

import json
import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from recipes import model_config

from moca3d_cli.cli import main
from moca3d_cli.data.images import read_photo
from moca3d_cli.errors import MocaError
from moca3d_cli.model import build_model, save_checkpoint
from moca3d_cli.model.random_backbone import make_random_original_checkpoint

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.usefixtures("one_thread")


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def huge_png(path: Path, side: int = 32000) -> Path:
    """A valid 1-bit gray PNG declaring side x side pixels, all black: ~100 KB on disk, 1 GPx decoded."""
    z = zlib.compressobj(9)
    row = bytes(1 + (side + 7) // 8)
    body = b"".join(z.compress(row) for _ in range(side)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", side, side, 1, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", body) + _chunk(b"IEND", b""))
    return path


def huge_jpeg(path: Path, width: int, height: int) -> Path:
    """A small JPEG whose frame header is rewritten to declare width x height (the scan data stops early:
    libjpeg fills the rest in grey, as for any truncated JPEG)."""
    ok, data = cv2.imencode(".jpg", np.full((64, 64, 3), 128, np.uint8))
    raw = bytearray(data.tobytes())
    sof = raw.index(b"\xff\xc0")
    raw[sof + 5:sof + 9] = struct.pack(">HH", height, width)
    path.write_bytes(bytes(raw))
    return path


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    root = tmp_path_factory.mktemp("limits")
    cfg = model_config(feature_channels=32, d_model=32, nhead=2, encoder_layers=1, decoder_layers=1,
                       dim_feedforward=64)
    torch.manual_seed(0)
    ckpt = save_checkpoint(root / "tiny.safetensors", build_model(cfg).eval(), cfg)
    return ckpt, make_random_original_checkpoint(root / "b.pth", embed_dim=32, depth=1, num_heads=2)


def _picture(path: Path, h: int = 120, w: int = 160, seed: int = 0) -> Path:
    cv2.imwrite(str(path), np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8))
    return path


def _predict(models, args, capsys) -> tuple[int, list[str], list[str]]:
    """The CLI's exit code, its error lines (stderr) and its log lines (stdout)."""
    ckpt, backbone = models
    capsys.readouterr()
    code = main(["predict", *args, "--checkpoint", str(ckpt), "--backbone", str(backbone), "--device", "cpu",
                 "--threads", "1"])
    captured = capsys.readouterr()
    return code, captured.err.strip().splitlines(), captured.out.splitlines()


def test_a_png_declaring_a_gigapixel_is_refused_from_its_header(models, tmp_path, capsys):
    big = huge_png(tmp_path / "big.png")
    assert big.stat().st_size < 200_000
    code, err, _ = _predict(models, [str(big), "--box", "10,10,100,100", "--out", str(tmp_path / "o")], capsys)
    assert code == 1 and len(err) == 1, err
    assert err[0].startswith("error: ") and "big.png" in err[0] and "32000x32000" in err[0] \
        and "predict.max_pixels" in err[0], err
    assert not (tmp_path / "o").exists()


def test_a_jpeg_past_pillows_bomb_limit_is_decoded_reduced(tmp_path):
    # 15000 x 12000 = 180 MP: Pillow raises its bomb error before telling the size; the size is still read.
    path = huge_jpeg(tmp_path / "wide.jpg", 15000, 12000)
    photo = read_photo(path, max_side_px=4096)
    assert (photo.width, photo.height) == (15000, 12000)
    assert photo.rgb.shape == (3000, 3750, 3)        # decoded at 1/4 (within 4096 px), never whole
    from moca3d_cli.data.images import ReadLimits

    photo = read_photo(path, limits=ReadLimits(max_pixels=20_000_000))        # the pixel budget alone
    assert photo.rgb.shape == (3000, 3750, 3)
    with pytest.raises(MocaError, match="exceeds predict.max_pixels"):          # even 1/8 over a tiny budget
        read_photo(path, limits=ReadLimits(max_pixels=1_000_000))


def test_file_size_is_checked_before_reading(models, tmp_path, capsys):
    sparse = tmp_path / "sparse.jpg"
    with open(sparse, "wb") as f:
        f.truncate(2 << 30)                # 2 GiB of holes: no disk, and it must not be read
    code, err, _ = _predict(models, [str(sparse), "--box", "10,10,100,100", "--out", str(tmp_path / "o")], capsys)
    assert code == 1 and len(err) == 1 and "sparse.jpg" in err[0] and "predict.max_file_mb" in err[0], err


def test_a_folder_run_skips_bad_pictures_by_name_and_counts_them(models, tmp_path, capsys):
    folder = tmp_path / "pics"
    folder.mkdir()
    _picture(folder / "good.jpg")
    huge_png(folder / "gigapixel.png")
    with open(folder / "sparse.jpg", "wb") as f:
        f.truncate(2 << 30)
    (folder / "garbage.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg" * 10)
    out = tmp_path / "o"
    code, err, logged = _predict(models, [str(folder), "--box", "10,10,100,100", "--out", str(out)], capsys)
    assert code == 0 and not err, err
    stats = json.loads((out / "manifest.json").read_text())["stats"]
    assert stats["images"] == 1 and stats["bad_images"] == 3
    text = "".join(logged)          # the console wraps long lines
    assert text.count("predict: skipped") == 3 and "3 picture(s) could not be read and were skipped" in text, text
    for name in ("gigapixel.png", "sparse.jpg", "garbage.jpg"):
        assert name in text, (name, text)


def test_max_side_px_must_be_a_real_size(models, tmp_path, capsys):
    image = _picture(tmp_path / "a.jpg")
    code, err, _ = _predict(models, [str(image), "--box", "10,10,100,100", "--out", str(tmp_path / "o"),
                                  "predict.max_side_px=-5"], capsys)
    assert code == 1 and len(err) == 1 and "predict.max_side_px must be ≥ 64, got -5" in err[0], err


def test_overlays_are_named_uniquely(models, tmp_path, capsys):
    (tmp_path / "d1").mkdir()
    (tmp_path / "d2").mkdir()
    pictures = [_picture(tmp_path / "d1" / "a.jpg", seed=1), _picture(tmp_path / "d1" / "a.png", seed=2),
                _picture(tmp_path / "d2" / "a.jpg", seed=3)]
    out = tmp_path / "o"
    code, err, _ = _predict(models, [str(tmp_path / "d1"), str(tmp_path / "d2"), "--box", "10,10,100,100",
                                  "--out", str(out), "--overlays"], capsys)
    assert code == 0, err
    overlays = sorted(p.relative_to(out / "overlays").as_posix() for p in (out / "overlays").rglob("*.png"))
    assert overlays == ["d1/a.jpg.png", "d1/a.png.png", "d2/a.jpg.png"]
    # Each overlay is drawn on its own picture.
    for picture, name in zip(pictures, ["d1/a.jpg.png", "d1/a.png.png", "d2/a.jpg.png"], strict=True):
        drawn = cv2.imread(str(out / "overlays" / name)).astype(int)
        original = cv2.imread(str(picture)).astype(int)
        assert np.abs(drawn - original)[:, 120:].mean() < 20       # right of the box: the picture untouched


def test_many_boxes_go_through_the_head_in_chunks_of_bounded_memory(models, tmp_path):
    """300 boxes on one picture: the head's peak memory stays within its budget (a 64 MB one here, as the
    recipe's 1024 MB holds ~95 boxes of this tiny model at once) and the answers are those of one box at a time."""
    ckpt, backbone = models
    code = f"""
import resource, sys, numpy as np, torch
from moca3d_cli import Predictor
torch.set_num_threads(1)
p = Predictor.from_files({str(ckpt)!r}, {str(backbone)!r}, device="cpu", threads=1, head_memory_mb=64)
rgb = np.random.default_rng(0).integers(0, 255, (240, 320, 3), dtype=np.uint8)
rng = np.random.default_rng(1)
xy = rng.uniform(0, 200, (300, 2))
boxes = np.concatenate([xy, xy + rng.uniform(20, 100, (300, 2))], axis=1).clip(0, [320, 240, 320, 240])
p(rgb, boxes[:2], color="rgb")
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
many = p(rgb, boxes, color="rgb")
grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
one = [p(rgb, boxes[i:i + 1], color="rgb")[0] for i in (0, 149, 299)]
for i, r in zip((0, 149, 299), one):
    np.testing.assert_allclose(many[i].corners_px, r.corners_px, rtol=1e-5, atol=1e-4)
print(p.head_boxes, grown // 1024)
"""
    done = subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, capture_output=True, text=True,
                          env={"PYTHONPATH": str(ROOT), "PATH": os.environ.get("PATH", "/usr/bin:/bin")})
    head_boxes, grown_mb = map(int, done.stdout.split())
    assert head_boxes < 300
    # All 300 at once: ~0.8 GB here (2.4 MB of padding masks and ~0.3 MB of maps per box); in chunks ~20 MB.
    assert grown_mb < 100, grown_mb
