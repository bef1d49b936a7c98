"""SAM2 box completion speed: image encoder once per image, then box prompts decoded as one batch.

Models: the tiny reference checkpoint (original format), and the real Hiera-L architecture with
random weights (transformers Sam2Model, which also runs the original checkpoints). Input 1024x1024
RGB (the model's own resolution, so the final upsampling is at 1024² too).

    python benchmarks/sam2.py [--device cpu|cuda] [--repeats 3] [--skip-large] [--reference DIR]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from rich.table import Table

from moca3d_cli.boxfill.sam2 import Sam2Predictor, load_sam2
from moca3d_cli.boxfill.sam2_checkpoint import RELEASED_SIZES
from moca3d_cli.console import print_table
from moca3d_cli.devices import resolve_device

ROOT = Path(__file__).resolve().parents[1]


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _time(fn, device, repeats):
    fn()  # warm-up (allocator, kernels)
    _sync(device)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        _sync(device)
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def _models(args, device):
    tiny = Path(args.reference) / "backbones" / "sam2_tiny_original.pt"
    t = time.perf_counter()
    yield "tiny .pt", load_sam2(tiny, device=device), time.perf_counter() - t
    if args.skip_large:
        return
    from transformers import Sam2Model

    t = time.perf_counter()
    hf = Sam2Model(RELEASED_SIZES["large"].hf_config())
    yield "L random", Sam2Predictor(hf, device), time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-large", action="store_true")
    ap.add_argument("--reference", default=str(ROOT / "tests" / "fixtures"))
    args = ap.parse_args()
    device = resolve_device(args.device)
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (1024, 1024, 3), dtype=np.uint8)
    boxes = np.array([[100 + 40 * i, 120 + 30 * i, 600 + 30 * i, 700 + 20 * i] for i in range(8)], dtype=np.float32)

    table = Table(title=f"SAM2 box prompts, 1024x1024 input, {device}"
                        + (f" ({torch.get_num_threads()} threads)" if device.type == "cpu" else ""))
    for col in ("model", "Mparams", "load s", "encoder s", "dec 1 s", "dec 8 s", "ms/prompt@8", "RSS GiB"):
        table.add_column(col, justify="left" if col == "model" else "right")
    for name, predictor, load_s in _models(args, device):
        with torch.inference_mode():
            params = sum(p.numel() for p in predictor.model.parameters()) / 1e6
            enc_s, feats = _time(lambda p=predictor: p.set_image(image), device, args.repeats)
            one_s, _ = _time(lambda p=predictor, f=feats: p.predict_boxes(f, boxes[:1]), device, args.repeats)
            eight_s, _ = _time(lambda p=predictor, f=feats: p.predict_boxes(f, boxes), device, args.repeats)
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
        table.add_row(name, f"{params:.1f}", f"{load_s:.2f}", f"{enc_s:.3f}", f"{one_s:.4f}", f"{eight_s:.4f}",
                      f"{eight_s / 8 * 1e3:.1f}", f"{rss:.2f}")
        del predictor, feats
    print_table(table)


if __name__ == "__main__":
    main()
