"""`moca3d predict` over a folder: images/s end to end, and where an image's time goes.

A folder of synthetic images (`moca3d synth`) with their 2D boxes as a detector's COCO results,
the demo's network (recipe `demo`, random weights) and its tiny random DINOv3 (64 wide, 2 blocks,
in the original .pth layout). First the real CLI run (`predict FOLDER --detections ...`), timed
whole; then the same work, stage by stage, through the components that run calls (read_photo,
the backbone pass, the head, decode/rectify, the JSON line), per image. With the tiny backbone the
numbers say what the pipeline around the network costs; a ViT-L/16 pass (~3-5 s per image on 2 CPU
cores) would dominate everything else.

    python benchmarks/predict.py [--images 50] [--batch-size 8] [--threads 1] [--device cpu] [--overlays]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from moca3d_cli.cli import main as cli  # noqa: E402
from moca3d_cli.console import print_table, set_quiet  # noqa: E402
from moca3d_cli.data.images import read_photo  # noqa: E402
from moca3d_cli.data.synth_scenes import SynthConfig, write_synth  # noqa: E402
from moca3d_cli.model import build_model, save_checkpoint  # noqa: E402
from moca3d_cli.model.backbone import make_random_original_checkpoint  # noqa: E402
from moca3d_cli.predictor import (
    Predictor,  # noqa: E402
    box_results,  # noqa: E402
)
from moca3d_cli.stages.predict_many import JSON_DIGITS, JSONL_EXTRA_DIGITS  # noqa: E402
from moca3d_cli.stages.train import load_recipe  # noqa: E402


def coco_results(synth: Path) -> list[dict]:
    """The synthetic objects' 2D boxes as COCO results (tight box, else the projected one, clipped)."""
    dets = []
    for f in sorted((synth / "Omni3D").glob("Syn*.json")):
        data = json.loads(f.read_text())
        images = {im["id"]: im for im in data["images"]}
        for a in data["annotations"]:
            im = images[a["image_id"]]
            box = a["bbox2D_tight"] if a["bbox2D_tight"][0] >= 0 else a["bbox2D_proj"]
            x1, x2 = np.clip([box[0], box[2]], 0, im["width"])
            y1, y2 = np.clip([box[1], box[3]], 0, im["height"])
            if x2 - x1 > 1 and y2 - y1 > 1:
                dets.append({"file_name": im["file_path"], "bbox": [float(x1), float(y1), float(x2 - x1),
                                                                     float(y2 - y1)],
                             "score": 0.9, "category_id": a["category_id"]})
    return dets


def build(root: Path, n_images: int) -> dict:
    set_quiet(True)
    try:
        write_synth(SynthConfig(images=n_images, seed=1), root / "synth")
    finally:
        set_quiet(False)
    recipe = load_recipe("demo", [])
    torch.manual_seed(0)
    checkpoint = save_checkpoint(root / "demo_random.safetensors", build_model(recipe.model).eval(), recipe.model)
    backbone = make_random_original_checkpoint(root / "dinov3_tiny.pth", embed_dim=recipe.model.feature_channels,
                                               depth=2, num_heads=2)
    dets = coco_results(root / "synth")
    (root / "dets.json").write_text(json.dumps(dets))
    return {"images": root / "synth", "dets": dets, "dets_file": root / "dets.json", "checkpoint": checkpoint,
            "backbone": backbone}


def breakdown(data: dict, predictor: Predictor) -> tuple[dict, int, int]:
    """Seconds per stage over all images, run as the folder run does (batches of `batch_size` images)."""
    batch_size = predictor.batch_size
    per_file: dict = {}
    for d in data["dets"]:
        x, y, w, h = d["bbox"]
        per_file.setdefault(data["images"] / d["file_name"], []).append([x, y, x + w, y + h])
    paths = sorted(per_file)
    t = dict.fromkeys(("decode image", "letterbox + normalise", "backbone", "head", "decode/rectify",
                       "JSON line"), 0.0)
    boxes = 0
    sync = torch.cuda.synchronize if predictor.device.type == "cuda" else (lambda: None)
    for start in range(0, len(paths), batch_size):
        chunk = paths[start:start + batch_size]
        t0 = time.perf_counter()
        items = [predictor.prepare(read_photo(p), per_file[p], name=str(p), warn=False) for p in chunk]
        t1 = time.perf_counter()
        pixels = predictor.pixels(items)
        t2 = time.perf_counter()
        feats = predictor.features(pixels)
        sync()
        t3 = time.perf_counter()
        outputs = predictor.heads(items, feats)
        t4 = time.perf_counter()
        decoded = predictor.decode(items, *outputs)
        t5 = time.perf_counter()
        for it, (dec, _) in zip(items, decoded, strict=True):
            for r in box_results(it.boxes_px, dec, it.K, it.K_assumed):
                json.dumps(r.to_dict(JSON_DIGITS + JSONL_EXTRA_DIGITS), allow_nan=False)
        t6 = time.perf_counter()
        boxes += len(np.concatenate([it.boxes_px for it in items]))
        for key, a, b in (("decode image", t0, t1), ("letterbox + normalise", t1, t2), ("backbone", t2, t3),
                          ("head", t3, t4), ("decode/rectify", t4, t5), ("JSON line", t5, t6)):
            t[key] += b - a
    return t, len(paths), boxes


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=50)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: steadier on a shared machine)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--overlays", action="store_true", help="also write overlays in the CLI run")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        data = build(root, args.images)
        n_files = len({d["file_name"] for d in data["dets"]})
        argv = ["predict", str(data["images"]), "--detections", str(data["dets_file"]), "--checkpoint",
                str(data["checkpoint"]), "--backbone", str(data["backbone"]), "--out", str(root / "pred"),
                "--device", args.device, "--batch-size", str(args.batch_size), "--quiet"]
        # Loading first, in this fresh process: the imports (transformers' DINOv3) are most of it.
        t0 = time.perf_counter()
        predictor = Predictor.from_files(data["checkpoint"], data["backbone"], device=args.device,
                                         batch_size=args.batch_size)
        load_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        if cli(argv + (["--overlays"] if args.overlays else [])) != 0:
            raise SystemExit("the predict run failed")
        wall = time.perf_counter() - t0
        set_quiet(False)            # the CLI's --quiet stays set for the process
        stages, n_images, n_boxes = breakdown(data, predictor)

    table = Table(title=f"predict: {n_images} images, {n_boxes} boxes, batch {args.batch_size}, "
                        f"{args.threads} torch thread(s), {args.device}")
    table.add_column("stage")
    table.add_column("ms / image", justify="right")
    table.add_column("share", justify="right")
    total = sum(stages.values())
    for name, sec in stages.items():
        table.add_row(name, f"{1000 * sec / n_images:.1f}", f"{100 * sec / total:.0f} %")
    table.add_row("sum of stages", f"{1000 * total / n_images:.1f}", "100 %")
    print_table(table)
    print(f"model loading in a fresh process (imports included): {load_s:.2f} s")
    print(f"CLI folder run ({n_files} images with boxes{', overlays' if args.overlays else ''}; it loads the "
          f"models once more, imports warm, and writes the manifest): {wall:.2f} s wall = {n_files / wall:.2f} "
          f"images/s, {n_boxes / wall:.1f} boxes/s")


if __name__ == "__main__":
    main()
