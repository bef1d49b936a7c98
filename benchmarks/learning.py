"""Learning curves of the demo recipe: the random and the pretrained backbone, val PAG_uv, PAG_d and
IoU3D against training samples seen, on the same data, schedule and seed.

Data: `moca3d synth` (the demo's images, `--seed`) -> prepare (demo recipe) -> cache-features twice,
with the shipped pretrained backbone and with the demo's random one (`demo.backbone=random`).
Training: the demo recipe with `train.epochs` set from the budget (the demo's 512-sample epochs);
every epoch's validation row (EMA weights, `results.csv`) is one point. The budget is a number of
samples per backbone, the same for both; the default (`--budget-min 40`, the issue's 30–45 min on 2
cores for both runs) is converted at QUIET_RATE, the demo recipe's training rate on a quiet 2-core
EPYC (docs/demo.md).
It prints, for each curve, the samples after which it stays within 10% (of its whole range) of its
final value: where it flattens.

    python benchmarks/learning.py [--budget-min 40 | --budget-samples N] [--images 500] [--seed 0]
                                  [--out DIR] [--png docs/images/learning_curves.png] [--quick]
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import shutil
import tempfile
import time
from pathlib import Path

from moca3d_cli.console import log, set_quiet
from moca3d_cli.data.synth_scenes import OMNI3D_DIR, SynthConfig, write_synth
from moca3d_cli.recipe_loader import load_sections
from moca3d_cli.stages.cache_features import FeaturesConfig, run_cache_features
from moca3d_cli.stages.demo import DemoConfig, write_backbone
from moca3d_cli.stages.prepare import PrepareConfig, run_prepare
from moca3d_cli.stages.train import load_recipe, run_train

RECIPE = "demo"
EPOCH_LENGTH = 512
BACKBONES = ("pretrained", "random")
METRICS = (("val_pag_uv_px512_ema", "val PAG_uv px512 ↓"), ("val_pag_d_pct_ema", "val PAG_d % ↓"),
           ("val_iou3d_ema", "val IoU3D ↑"))
QUIET_RATE = 28.0          # training samples/s of the demo recipe, quiet 2-core EPYC (24-47, docs/demo.md)
QUICK = {"images": 60, "epochs": 2, "extra": ["train.val_samples=16", "train.epoch_length=64"]}


def build_features(out: Path, images: int, seed: int) -> tuple[Path, dict[str, Path]]:
    """synth -> prepared, and one feature store per backbone."""
    synth, prepared = out / "synth", out / "prepared"
    write_synth(SynthConfig(images=images, seed=seed), synth)
    sections = load_sections(RECIPE, None, {"prepare": PrepareConfig, "features": FeaturesConfig, "demo": DemoConfig})
    model = load_recipe(RECIPE).model
    run_prepare(sections["prepare"], [synth / OMNI3D_DIR], synth, prepared, letterbox_px=model.input_size,
                source=f"recipe {RECIPE}")
    features = {}
    for name in BACKBONES:
        demo = dataclasses.replace(sections["demo"], backbone=name)
        path = out / f"backbone_{name}.pth"
        log(f"{name}: {write_backbone(demo, model, path, seed)}")
        features[name] = out / f"features_{name}"
        run_cache_features(prepared, path, features[name],
                           dataclasses.replace(sections["features"], batch_size=8, num_workers=0, dtype="fp32",
                                               device="cpu"))
    return prepared, features


def curve(results_csv: Path, epoch_length: int) -> dict[str, list[float]]:
    with open(results_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    out = {"samples": [(int(r["epoch"]) + 1) * epoch_length for r in rows]}
    for key, _ in METRICS:
        out[key] = [float(r[key]) for r in rows]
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


def plot(curves: dict[str, dict], png: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(METRICS), figsize=(13, 3.6))
    for ax, (key, label) in zip(axes, METRICS, strict=True):
        for name, c in curves.items():
            ax.plot(c["samples"], c[key], marker="o", markersize=2, label=f"{name} backbone")
        ax.set_xlabel("training samples seen")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--budget-min", type=float, default=40.0, help="wall minutes for both runs (default 40)")
    ap.add_argument("--budget-samples", type=int, default=None, help="samples per backbone (overrides --budget-min)")
    ap.add_argument("--images", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="keep the artifacts here (default: a temporary folder)")
    ap.add_argument("--png", type=Path, default=Path("docs/images/learning_curves.png"))
    ap.add_argument("--quick", action="store_true", help="a tiny budget: checks the script end to end")
    args = ap.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="moca3d-learning-"))
    images = QUICK["images"] if args.quick else args.images
    set_quiet(True)
    try:
        prepared, features = build_features(out, images, args.seed)
        samples = args.budget_samples or int(args.budget_min * 60 / len(BACKBONES) * QUIET_RATE)
        epochs = QUICK["epochs"] if args.quick else max(1, samples // EPOCH_LENGTH)
        recipe = load_recipe(RECIPE, [f"train.epochs={epochs}", f"train.seed={args.seed}",
                                      *(QUICK["extra"] if args.quick else [])])
        curves, times = {}, {}
        for name in BACKBONES:
            t0 = time.process_time()
            run_train(recipe, prepared, features[name], out / f"train_{name}")
            times[name] = time.process_time() - t0
            curves[name] = curve(out / f"train_{name}" / "results.csv", recipe.train.epoch_length)
    finally:
        set_quiet(False)
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)
    report = {name: {"train_cpu_s": times[name], **{key: summary(c["samples"], c[key], key) for key, _ in METRICS}}
              for name, c in curves.items()}
    plot(curves, args.png, f"demo recipe, synth seed {args.seed}, {images} images; val split, EMA weights")
    args.png.with_suffix(".json").write_text(json.dumps({"curves": curves, "summary": report}, indent=1))
    for name, r in report.items():
        log(f"{name} ({r['train_cpu_s']:.0f} CPU s): " + "; ".join(
            f"{k}: final {r[k]['final']:.3f}, best {r[k]['best']:.3f}, flattens at {r[k]['flattens_at_samples']} "
            f"samples" for k, _ in METRICS))
    log(f"plot: {args.png}")
    return report


if __name__ == "__main__":
    main()
