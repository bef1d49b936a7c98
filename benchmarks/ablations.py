"""The paper's ablation table (Table 4) in miniature: MoCA3D, MoCA3D without the box prior and the
direct regressor, trained on the same synthetic data with the same sample budget and seed, each
evaluated on the test split.

Data: `moca3d synth` -> prepare (demo recipe) -> cache-features with the demo's backbone (by default
the shipped tiny ViT pretrained on our renders, `--backbone random` the random one; the original
.pth layout through the real loader). Models: the demo recipe's sizes; the variants
change one key each, as the recipes `ablation_no_box_prior` (`model.use_box_prior=false`) and
`ablation_direct` (`model.head=direct`) do on the paper's recipe. Any `section.key=value` given on
the command line applies to all three. The budget is the number of training samples drawn
(`train.epochs` x `train.epoch_length`). The default is sized from the demo's rate (9 x 512
samples within its 4 min 19 s on an idle 2-core CPU) to about 30 minutes there; it was not run in
full. On a shared machine it is far slower: `--budget-samples 2048` took 37 min at load ~10.

The paper's numbers (Omni3D, DINOv3 ViT-L/16, 120 x 50,000 samples) are printed beside ours for
the layout only: a tiny backbone on synthetic boxes says which way a change goes here, not there.

    python benchmarks/ablations.py [--budget-samples 12288] [--images 500] [--seed 0] [--out DIR] [--quick]
                                   [--backbone pretrained|random] [section.key=value ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import tempfile
import time
from pathlib import Path

from rich.table import Table

from moca3d_cli.config.data import FeaturesConfig, PrepareConfig
from moca3d_cli.config.demo import DemoConfig
from moca3d_cli.config.eval import EvalConfig
from moca3d_cli.console import log, print_table, set_quiet
from moca3d_cli.data.synth_scenes import OMNI3D_DIR, SynthConfig, write_synth
from moca3d_cli.model import load_model
from moca3d_cli.recipe_loader import load_sections
from moca3d_cli.stages.cache_features import run_cache_features
from moca3d_cli.stages.demo import write_backbone
from moca3d_cli.stages.eval.evaluate import run_eval
from moca3d_cli.stages.prepare import run_prepare
from moca3d_cli.stages.train import BEST_WEIGHTS, load_recipe, run_train

RECIPE = "demo"
# (name, overrides on the demo recipe, the paper's Table 4: PAG_uv px512, PAG_d %, IoU3D)
VARIANTS = (
    ("MoCA3D", [], (16.05, 10.83, 0.3768)),
    ("MoCA3D w/o box prior", ["model.use_box_prior=false"], (16.35, 10.88, 0.3736)),
    ("direct regression", ["model.head=direct"], (17.38, 14.89, 0.3064)),
)
DEFAULT_BUDGET = 12288          # 24 epochs of the demo's 512 samples
EPOCH_LENGTH = 512              # the demo's; a smaller budget uses fewer, not shorter, epochs
QUICK = {"images": 60, "budget": 64, "extra": ["train.val_samples=16"]}


def schedule(budget: int, epoch_length: int = EPOCH_LENGTH) -> list[str]:
    """`train.epochs` x `train.epoch_length` = the budget (rounded down to whole epochs, at least one)."""
    length = min(epoch_length, budget)
    return [f"train.epochs={max(1, budget // length)}", f"train.epoch_length={length}"]


def build_data(out: Path, images: int, seed: int, model, backbone_kind: str = "pretrained") -> tuple[Path, Path]:
    """synth -> prepared -> features, shared by every variant."""
    synth, prepared, features = out / "synth", out / "prepared", out / "features"
    write_synth(SynthConfig(images=images, seed=seed), synth)
    sections = load_sections(RECIPE, [f"demo.backbone={backbone_kind}"],
                             {"prepare": PrepareConfig, "features": FeaturesConfig, "demo": DemoConfig})
    run_prepare(sections["prepare"], [synth / OMNI3D_DIR], synth, prepared, letterbox_px=model.input_size,
                source=f"recipe {RECIPE}")
    backbone = out / "dinov3_vit_tiny.pth"
    write_backbone(sections["demo"], model, backbone, seed)
    run_cache_features(prepared, backbone, features,
                       dataclasses.replace(sections["features"], batch_size=8, num_workers=0, dtype="fp32",
                                           device="cpu"))
    return prepared, features


def run_variant(out: Path, prepared: Path, features: Path, overrides: list[str]) -> dict:
    recipe = load_recipe(RECIPE, overrides)
    t0 = time.perf_counter()
    run_train(recipe, prepared, features, out / "train")
    train_s = time.perf_counter() - t0
    checkpoint = out / "train" / BEST_WEIGHTS
    eval_cfg = load_sections(RECIPE, None, {"eval": EvalConfig})["eval"]
    metrics = run_eval(eval_cfg, prepared, out / "eval", checkpoint=checkpoint, features=features)
    # Trainable ones: without the prior its weights stay in the checkpoint (same keys), frozen and unused.
    params = sum(p.numel() for p in load_model(checkpoint).parameters() if p.requires_grad)
    total = metrics["total"]
    return {"pag_uv_px512": total["pag_uv_px512"], "pag_d_pct": total["pag_d_pct"], "iou3d": total["iou3d"],
            "n": total["n"], "params_m": params / 1e6, "train_s": train_s}


def table(rows: list[tuple[str, tuple, dict]], title: str) -> Table:
    t = Table(title=title)
    for col in ("model", "PAG_uv px512 ↓ (paper)", "PAG_d % ↓ (paper)", "IoU3D ↑ (paper)", "params M", "train s"):
        t.add_column(col, justify="left" if col == "model" else "right")
    for name, paper, r in rows:
        t.add_row(name, f"{r['pag_uv_px512']:.2f} ({paper[0]:.2f})", f"{r['pag_d_pct']:.2f} ({paper[1]:.2f})",
                  f"{r['iou3d']:.4f} ({paper[2]:.4f})", f"{r['params_m']:.3f}", f"{r['train_s']:.0f}")
    return t


def main(argv: list[str] | None = None) -> list[tuple[str, tuple, dict]]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--budget-samples", type=int, default=None, help=f"training samples (default {DEFAULT_BUDGET})")
    ap.add_argument("--images", type=int, default=None, help="synthetic images (default 500, as the demo)")
    ap.add_argument("--seed", type=int, default=0, help="data, backbone and training seed, the same for all")
    ap.add_argument("--out", type=Path, default=None, help="keep every artifact here (default: a temporary folder)")
    ap.add_argument("--quick", action="store_true", help="a tiny budget: checks the script end to end")
    ap.add_argument("--backbone", choices=("pretrained", "random"), default="pretrained",
                    help="the demo's shipped pretrained backbone (default) or its random one")
    ap.add_argument("overrides", nargs="*", help="section.key=value for all three variants")
    args = ap.parse_args(argv)
    images = args.images or (QUICK["images"] if args.quick else 500)
    budget = args.budget_samples or (QUICK["budget"] if args.quick else DEFAULT_BUDGET)
    shared = [*schedule(budget), f"train.seed={args.seed}", *(QUICK["extra"] if args.quick else []), *args.overrides]
    model = load_recipe(RECIPE, shared).model
    out = args.out or Path(tempfile.mkdtemp(prefix="moca3d-ablations-"))
    set_quiet(True)
    try:
        t0 = time.perf_counter()
        prepared, features = build_data(out, images, args.seed, model, args.backbone)
        data_s = time.perf_counter() - t0
        rows = [(name, paper, run_variant(out / name.replace(" ", "_").replace("/", ""), prepared, features,
                                          [*shared, *changes])) for name, changes, paper in VARIANTS]
    finally:
        set_quiet(False)
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)
    n = rows[0][2]["n"]
    label = "" if budget == DEFAULT_BUDGET and images == 500 else " (REDUCED)"
    print_table(table(rows, f"Table 4 in miniature{label}: {budget} samples, {images} synth images, seed {args.seed}, "
                            f"{args.backbone} backbone, test {n} boxes; paper: Omni3D, 6M samples"))
    log(f"data (synth, prepare, features): {data_s:.0f} s; overrides: {' '.join(shared)}")
    return rows


if __name__ == "__main__":
    main()
