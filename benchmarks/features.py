"""cache-features speed: ViT-L/16 forward alone vs the whole stage, and HDF5 random reads.

    python benchmarks/features.py [--images 3] [--dtypes fp32,bf16] [--store-images 256] [--tiny]

(a) the backbone forward at batch 1 on a 512x512 input (random weights, the real ViT-L/16
architecture, written in the original .pth layout and loaded through the real loader);
(b) `run_cache_features` on `--images` real images of the same count, same dtype, batch 1;
the ratio stage/forward per image is the overhead of decoding, letterboxing and writing (target <= 1.10).
(c) random single-image reads through FeatureReader from a store of `--store-images` images,
cold (page cache dropped with posix_fadvise) and hot.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from moca3d_cli.artifacts import publish  # noqa: E402
from moca3d_cli.config.data import FeaturesConfig
from moca3d_cli.config.model import paper_config  # noqa: E402
from moca3d_cli.console import set_quiet  # noqa: E402
from moca3d_cli.data.features import FeatureReader, StoreWriter  # noqa: E402
from moca3d_cli.data.samples import SAMPLES_FILE, Samples, write_samples  # noqa: E402
from moca3d_cli.model.backbone import load_backbone  # noqa: E402
from moca3d_cli.model.random_backbone import make_random_original_checkpoint  # noqa: E402
from moca3d_cli.recipe_loader import load_sections  # noqa: E402
from moca3d_cli.stages.cache_features import run_cache_features  # noqa: E402


def write_images_prepared(tmp: Path, n: int) -> Path:
    import cv2

    root = tmp / "images"
    root.mkdir()
    rng = np.random.default_rng(0)
    files = []
    for i in range(n):
        img = cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (7, 7), 0)
        cv2.imwrite(str(root / f"{i:04d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 90])
        files.append(f"{i:04d}.jpg")
    z = np.zeros
    samples = Samples(
        ann_id=np.arange(n, dtype=np.int64), image_index=np.arange(n, dtype=np.int64),
        dataset=np.array(["SUNRGBD"] * n), split=np.array(["train"] * n), corners_norm=z((n, 8, 2), np.float32),
        box_norm=z((n, 4), np.float32), depth_virtual=z((n, 8), np.float32), depth_m=z((n, 8), np.float32),
        K=np.tile(np.eye(3, dtype=np.float32), (n, 1, 1)), bbox3d_cam=z((n, 8, 3), np.float32),
        corner_order=np.tile(np.arange(8, dtype=np.int8), (n, 1)), letterbox=z((n, 4), np.float32),
        box_px=z((n, 4), np.float32), box_source=np.array(["annotated"] * n), file_path=np.array(files),
        width=np.full(n, 640), height=np.full(n, 480), image_id=np.arange(n, dtype=np.int64), images_root=str(root),
        letterbox_px=paper_config().input_size)
    with publish(tmp / "prepared", "prepared", {"benchmark": n}, []) as pub:
        write_samples(pub.path / SAMPLES_FILE, samples)
    return tmp / "prepared"


def forward_seconds(ckpt: Path, dtype: str, n: int) -> float:
    backbone = load_backbone(ckpt, "cpu", dtype)
    x = torch.randn(1, 3, 512, 512)
    backbone.features(x)  # warm-up (oneDNN kernel selection)
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        backbone.features(x)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def stage_seconds(prepared: Path, ckpt: Path, out: Path, dtype: str, n: int) -> float:
    cfg = load_sections("omni3d_paper", None, {"features": FeaturesConfig})["features"]
    stats = run_cache_features(prepared, ckpt, out, dataclasses.replace(cfg, dtype=dtype, batch_size=1, device="cpu"))
    # The stage's own loop (decode + forward + fp16 check + write + progress), without loading the model;
    # steady state also leaves out the one-off start of the decoding workers (until the first batch).
    return stats["seconds"] / n, (stats["seconds"] - stats["startup_seconds"]) / n


def drop_cache(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def read_rates(tmp: Path, n: int, channels: int) -> tuple[float, float, float]:
    path = tmp / "store.h5"
    StoreWriter.create(path, [f"{i}.jpg" for i in range(n)], channels, (32, 32), {"benchmark": 1})
    writer = StoreWriter(path)
    rng = np.random.default_rng(0)
    block = rng.standard_normal((8, channels, 32, 32)).astype(np.float16)
    t0 = time.perf_counter()
    for start in range(0, n, 8):
        rows = list(range(start, min(start + 8, n)))
        writer.write(rows, block[:len(rows)])
    writer.close()
    write_mib_s = n * channels * 32 * 32 * 2 / 2**20 / (time.perf_counter() - t0)
    order = rng.permutation(n)
    rates = []
    for cold in (True, False):
        if cold:
            drop_cache(path)
        reader = FeatureReader(path)
        t0 = time.perf_counter()
        for i in order:
            reader[int(i)]
        rates.append(n / (time.perf_counter() - t0))
        reader.close()
    return write_mib_s, rates[0], rates[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=3, help="images for the forward and stage timings")
    ap.add_argument("--dtypes", default="fp32,bf16")
    ap.add_argument("--store-images", type=int, default=256, help="images in the HDF5 read benchmark")
    ap.add_argument("--tiny", action="store_true", help="a 64-wide 2-layer DINOv3 instead of ViT-L (smoke run)")
    args = ap.parse_args()
    set_quiet(True)
    dims = dict(embed_dim=64, depth=2, num_heads=2) if args.tiny else dict(embed_dim=1024, depth=24, num_heads=16)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, os.cpu_count()={os.cpu_count()}, "
          f"load average {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        t0 = time.perf_counter()
        ckpt = make_random_original_checkpoint(tmp / "dinov3_vitl16_random.pth", **dims)
        print(f"random checkpoint ({'tiny' if args.tiny else 'ViT-L/16'}, {ckpt.stat().st_size / 2**20:.0f} MiB) "
              f"written in {time.perf_counter() - t0:.1f} s")
        t0 = time.perf_counter()
        load_backbone(ckpt, "cpu")
        print(f"load_backbone: {time.perf_counter() - t0:.2f} s")
        prepared = write_images_prepared(tmp, args.images)
        rows = []
        for dtype in args.dtypes.split(","):
            fwd = forward_seconds(ckpt, dtype, args.images)
            total, steady = stage_seconds(prepared, ckpt, tmp / f"features_{dtype}", dtype, args.images)
            rows.append((dtype, fwd, total, steady))
        print(f"\n{'dtype':6} {'forward s/img':>14} {'stage s/img':>12} {'ratio':>6} {'steady s/img':>13} {'ratio':>6}")
        for dtype, fwd, total, steady in rows:
            print(f"{dtype:6} {fwd:14.3f} {total:12.3f} {total / fwd:6.3f} {steady:13.3f} {steady / fwd:6.3f}")
        write_mib_s, cold, hot = read_rates(tmp, args.store_images, dims["embed_dim"])
        size_mib = args.store_images * dims["embed_dim"] * 32 * 32 * 2 / 2**20
        print(f"\nHDF5 store, {args.store_images} images ({size_mib:.0f} MiB, uncompressed, one chunk per image):")
        print(f"  write {write_mib_s:.0f} MiB/s; random reads via FeatureReader: cold {cold:.0f} img/s, "
              f"hot {hot:.0f} img/s")


if __name__ == "__main__":
    main()
