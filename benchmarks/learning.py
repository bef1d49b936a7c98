"""Learning curves of the demo recipe's network at several resolutions: test PAG_uv, PAG_d and IoU3D
against training samples seen, one fixed budget, on 500 and on 5 000 synthetic images.

The variants keep the paper's architecture family (full-image heatmaps and depth maps, the box prior
map, soft-argmax) and change only the letterbox, the token size and the heatmap cell:

  cells16_tokens32_512   today's demo: 512 letterbox, 32-px tokens (16×16), 16-px cells (32×32 heatmaps)
  cells8_tokens32_512    the same tokens, 8-px cells (64×64 heatmaps)
  cells4_tokens16_256    the paper's ratios at a 256 letterbox: 16-px tokens (16×16), 4-px cells (64×64)
  cells4_tokens16_512    the paper's ratios at 512: 16-px tokens (32×32), 4-px cells (128×128)
  direct_tokens16_256    reference line: the direct regressor (RoI-Align + MLP) on the 256 tokens

All variants read one backbone (`--backbone`, default the shipped one) with its patch embedding resampled
exactly to the variant's token size: a 16-px kernel is the 32-px one summed over 2×2 pixel blocks, so on a
256 letterbox it sees what the 32-px kernel sees on the same picture at 512 upsampled ×2 (and a 32-px kernel
is the 16-px one spread over 2×2 blocks and divided by 4). The RoPE positions are relative, so the grid
size is free. Every epoch's validation row (EMA weights) is scored on the **test** split (`train.val_split`);
all PAG_uv figures are in the paper's 512 frame whatever the letterbox (metrics.PAPER_FRAME_PX). The
box-corner and category-size baselines are drawn as reference lines. It prints per variant the final and best
values, where the curve flattens, and the CPU seconds per training sample (`--threads`, default 1).

    python benchmarks/learning.py [--budget-samples 4096] [--images 500,5000] [--variants a,b,...]
                                  [--seed 0] [--threads 1] [--out DIR] [--png docs/images/learning_curves.png]
                                  [--quick] [--replot]
"""

from __future__ import annotations

import argparse
import csv
import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from moca3d_cli.baselines import BASELINES
from moca3d_cli.config.data import FeaturesConfig, PrepareConfig
from moca3d_cli.console import PlainTable, log, print_table, set_quiet
from moca3d_cli.data.samples import read_samples
from moca3d_cli.data.synth_scenes import OMNI3D_DIR, SynthConfig, write_synth
from moca3d_cli.metrics import instance_metrics
from moca3d_cli.recipe_loader import load_sections
from moca3d_cli.stages.cache_features import run_cache_features
from moca3d_cli.stages.eval.evaluate import ground_truth
from moca3d_cli.stages.prepare import run_prepare
from moca3d_cli.stages.pretrain_backbone import shipped_backbone
from moca3d_cli.stages.train import load_recipe, read_results, run_train

RECIPE = "demo"
EPOCH_LENGTH = 512
# name -> (input_size, patch_size, heatmap_size, head)
VARIANTS = {
    "cells16_tokens32_512": (512, 32, 32, "heatmap"),
    "cells8_tokens32_512": (512, 32, 64, "heatmap"),
    "cells4_tokens16_256": (256, 16, 64, "heatmap"),
    "cells4_tokens16_512": (512, 16, 128, "heatmap"),
    "direct_tokens16_256": (256, 16, 64, "direct"),
}
METRICS = (("val_pag_uv_px512_ema", "pag_uv_px512", "test PAG_uv px512 ↓"),
           ("val_pag_d_pct_ema", "pag_d_pct", "test PAG_d % ↓"),
           ("val_iou3d_ema", "iou3d", "test IoU3D ↑"))
QUICK = {"images": [60], "budget": 128, "variants": ["cells16_tokens32_512", "cells4_tokens16_256"],
         "extra": ["train.epoch_length=64"]}


def resampled_patch_embedding(weight: torch.Tensor, patch_size: int) -> torch.Tensor:
    """A (D, 3, P, P) patch kernel resized to side `patch_size` (P times a power of two) so that it sees exactly
    what P saw: halving sums each 2×2 block (P on the picture upsampled ×2 by repetition), doubling spreads each
    weight over a 2×2 block divided by 4 (P on the picture averaged over 2×2 blocks)."""
    while weight.shape[-1] > patch_size:
        weight = torch.nn.functional.avg_pool2d(weight.float(), 2) * 4.0
    while weight.shape[-1] < patch_size:
        weight = weight.float().repeat_interleave(2, dim=-1).repeat_interleave(2, dim=-2) / 4.0
    if weight.shape[-1] != patch_size:
        raise ValueError(f"patch size {patch_size} is not the backbone's times a power of two")
    return weight


def write_backbone(src: Path, patch_size: int, out: Path) -> Path:
    sd = torch.load(src, map_location="cpu", weights_only=True)
    key = "patch_embed.proj.weight"
    sd[key] = resampled_patch_embedding(sd[key], patch_size).to(sd[key].dtype)
    torch.save(sd, out)
    return out


def build_data(out: Path, images: int, seed: int, variants: list[str], backbone: Path) -> dict:
    """synth once; prepared per letterbox; features per (letterbox, patch): {(size, patch): (prepared, features)}."""
    synth = out / "synth"
    if not (synth / OMNI3D_DIR / "stats.json").is_file():          # a finished part of an earlier run is kept
        write_synth(SynthConfig(images=images, seed=seed), synth, overwrite=True)
    sections = load_sections(RECIPE, None, {"prepare": PrepareConfig, "features": FeaturesConfig})
    data = {}
    for size, patch, _, _ in sorted({VARIANTS[v] for v in variants}):
        if (size, patch) in data:
            continue
        prepared = out / f"prepared_{size}"
        if not (prepared / "manifest.json").is_file():
            run_prepare(sections["prepare"], [synth / OMNI3D_DIR], synth, prepared, letterbox_px=size,
                        source=f"recipe {RECIPE}", overwrite=True)
        features = out / f"features_{size}_p{patch}"
        path = write_backbone(backbone, patch, out / f"backbone_p{patch}.pth")
        feat_cfg = sections["features"]
        feat_cfg.batch_size, feat_cfg.num_workers, feat_cfg.dtype, feat_cfg.device = 8, 0, "fp32", "cpu"
        if not (features / "manifest.json").is_file():
            run_cache_features(prepared, path, features, feat_cfg, resume=features.exists())
        data[(size, patch)] = (prepared, features)
    return data


def baselines(prepared: Path) -> dict[str, dict[str, float]]:
    """The reference lines: each baseline of eval (evaluate.BASELINES) pooled over the test split."""
    samples = read_samples(prepared, split="test")
    train = read_samples(prepared, split="train")
    gt = ground_truth(samples)
    out = {}
    for name, make in BASELINES.items():
        uv, depth = make(samples, train, 1.0)
        m = instance_metrics(uv, depth, **gt)
        out[name] = {key: float(np.mean(m[key])) for _, key, _ in METRICS}
    return out


def curve(results_csv: Path, epoch_length: int) -> dict[str, list[float]]:
    with open(results_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    out = {"samples": [(int(r["epoch"]) + 1) * epoch_length for r in rows]}
    for col, key, _ in METRICS:
        out[key] = [float(r[col]) for r in rows]
    return out


def flattens_at(samples: list[int], values: list[float], tolerance: float = 0.1) -> int:
    """The first sample count after which the curve stays within `tolerance` of its range from its final value."""
    span = max(values) - min(values)
    final = values[-1]
    for i in range(len(values)):
        if all(abs(v - final) <= tolerance * span for v in values[i:]):
            return samples[i]
    return samples[-1]


def summary(samples: list[int], values: list[float], key: str) -> dict:
    best = max(values) if "iou" in key else min(values)
    return {"final": values[-1], "best": best, "flattens_at_samples": flattens_at(samples, values)}


def plot(study: dict, png: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = list(study)
    fig, axes = plt.subplots(len(sizes), len(METRICS), figsize=(14, 3.6 * len(sizes)), squeeze=False)
    for row, images in enumerate(sizes):
        for ax, (_, key, label) in zip(axes[row], METRICS, strict=True):
            for name, run in study[images]["variants"].items():
                style = "--" if VARIANTS[name][3] == "direct" else "-"
                ax.plot(run["curve"]["samples"], run["curve"][key], style, marker="o", markersize=2, label=name)
            for (name, values), color in zip(study[images]["baselines"].items(), ("0.3", "0.6"), strict=False):
                ax.axhline(values[key], color=color, linestyle=":", label=f"baseline: {name}")
            ax.set_xlabel("training samples seen")
            if key != "iou3d":
                ax.set_yscale("log")          # the first epochs are far above where the curves end
            ax.set_title(f"{label}, {images} images", fontsize=9)
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=100)
    plt.close(fig)


def train_variant(name: str, data: dict, out: Path, epochs: int, seed: int, extra: list[str]) -> dict:
    size, patch, heatmap, head = VARIANTS[name]
    prepared, features = data[(size, patch)]
    recipe = load_recipe(RECIPE, [f"train.epochs={epochs}", f"train.seed={seed}", "train.val_split=test",
                                  "train.val_samples=100000", f"model.input_size={size}", f"model.patch_size={patch}",
                                  f"model.heatmap_size={heatmap}", f"model.head={head}", *extra])
    if (out / "manifest.json").is_file():                          # finished in an earlier run: its rows
        cpu_s = sum(float(r["cpu_s"]) for r in read_results(out / "results.csv"))
    else:
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.process_time()
        run_train(recipe, prepared, features, out)
        cpu_s = time.process_time() - t0
    c = curve(out / "results.csv", recipe.train.epoch_length)
    samples = c["samples"][-1]
    return {"curve": c, "cpu_s": cpu_s, "cpu_s_per_sample": cpu_s / samples,
            **{key: summary(c["samples"], c[key], key) for _, key, _ in METRICS}}


def print_study(study: dict) -> None:
    table = PlainTable(title="resolution study: test split, EMA weights, PAG_uv in the 512 frame")
    for col in ("images", "variant", "PAG_uv px512 ↓", "PAG_d % ↓", "IoU3D ↑", "PAG_uv flat at", "CPU s/sample"):
        table.add_column(col, justify="left" if col == "variant" else "right")
    for images, block in study.items():
        for name, r in block["variants"].items():
            table.add_row(str(images), name, f"{r['pag_uv_px512']['final']:.2f}", f"{r['pag_d_pct']['final']:.1f}",
                          f"{r['iou3d']['final']:.3f}", str(r["pag_uv_px512"]["flattens_at_samples"]),
                          f"{r['cpu_s_per_sample']:.4f}")
        for name, b in block["baselines"].items():
            table.add_row(str(images), f"baseline: {name}", f"{b['pag_uv_px512']:.2f}", f"{b['pag_d_pct']:.1f}",
                          f"{b['iou3d']:.3f}", "", "")
    print_table(table)


def markdown(study: dict) -> str:
    """The table as docs/demo.md shows it."""
    lines = ["| images | variant | PAG_uv px512 ↓ | PAG_d % ↓ | IoU3D ↑ | PAG_uv flat at (samples) | CPU s / sample |",
             "|---|---|---|---|---|---|---|"]
    for images, block in study.items():
        for name, r in block["variants"].items():
            lines.append(f"| {images} | `{name}` | {r['pag_uv_px512']['final']:.2f} | {r['pag_d_pct']['final']:.1f} | "
                         f"{r['iou3d']['final']:.3f} | {r['pag_uv_px512']['flattens_at_samples']} | "
                         f"{r['cpu_s_per_sample']:.4f} |")
        for name, b in block["baselines"].items():
            lines.append(f"| {images} | baseline `{name}` | {b['pag_uv_px512']:.2f} | {b['pag_d_pct']:.1f} | "
                         f"{b['iou3d']:.3f} | | |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--budget-samples", type=int, default=4096, help="training samples per variant")
    ap.add_argument("--images", default="500,5000", help="dataset sizes, comma-separated")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--backbone", type=Path, default=None, help="a DINOv3-layout .pth (default: the shipped one)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (CPU s/sample is measured with these)")
    ap.add_argument("--out", type=Path, default=None, help="keep the artifacts here (default: a temporary folder); "
                    "a rerun on the same --out keeps what finished")
    ap.add_argument("--png", type=Path, default=Path("docs/images/learning_curves.png"))
    ap.add_argument("--quick", action="store_true", help="a tiny budget: checks the script end to end")
    ap.add_argument("--replot", action="store_true", help="only redraw the plot and table from --png's .json")
    args = ap.parse_args(argv)
    if args.replot:
        study = {int(k): v for k, v in json.loads(args.png.with_suffix(".json").read_text()).items()}
        plot(study, args.png, f"demo recipe at several resolutions, synth seed {args.seed}, {args.budget_samples} "
                              f"samples per run, {args.threads} thread(s); test split, EMA weights")
        print_study(study)
        print(markdown(study))
        return study
    torch.set_num_threads(args.threads)
    out = args.out or Path(tempfile.mkdtemp(prefix="moca3d-learning-"))
    sizes = QUICK["images"] if args.quick else [int(x) for x in args.images.split(",")]
    variants = QUICK["variants"] if args.quick else args.variants.split(",")
    budget = QUICK["budget"] if args.quick else args.budget_samples
    extra = QUICK["extra"] if args.quick else []
    epoch_length = 64 if args.quick else EPOCH_LENGTH
    backbone = args.backbone or shipped_backbone()[0]
    study: dict = {}
    set_quiet(True)
    try:
        for images in sizes:
            base = out / f"images{images}"
            data = build_data(base, images, args.seed, variants, backbone)
            study[images] = {"baselines": baselines(next(iter(data.values()))[0]), "variants": {}}
            for name in variants:
                study[images]["variants"][name] = train_variant(name, data, base / f"train_{name}",
                                                                max(1, budget // epoch_length), args.seed, extra)
                args.png.with_suffix(".json").write_text(json.dumps(study, indent=1))
    finally:
        set_quiet(False)
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)
    plot(study, args.png, f"demo recipe at several resolutions, synth seed {args.seed}, {budget} samples per run, "
                          f"{args.threads} thread(s); test split, EMA weights")
    print_study(study)
    print(markdown(study))
    log(f"plot: {args.png}")
    return study


if __name__ == "__main__":
    main()
