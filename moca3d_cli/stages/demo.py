"""`moca3d demo`: the whole chain on synthetic data, on a CPU, in minutes.

synth -> prepare -> cache-features -> train -> eval -> predict, each stage called as a user would
(same functions as the commands, recipe `pipelines/demo.yaml`), every artifact kept under one
folder so `moca3d status DIR/eval` or `DIR/predict` shows the chain:

  DIR/synth/        Omni3D-layout synthetic dataset (JSONs + JPEGs)
  DIR/prepared/     moca3d prepare (box_fill projected, as the demo recipe says)
  DIR/dinov3_vit_tiny.pth   a small random DINOv3 ViT in the original hub .pth layout, read back
                    through the real loader (no weights are downloaded)
  DIR/features/     moca3d cache-features
  DIR/train/        moca3d train --recipe demo
  DIR/eval/         moca3d eval on the test split (model and the box-corner baseline)
  DIR/predict/      moca3d predict on a test image (held out from training) with its K

A random backbone still gives features that carry the image content, so the network learns the
geometry of the synthetic boxes from them; the numbers say nothing about DINOv3 itself.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..artifacts import LOCK_SUFFIX
from ..console import log, print_table
from ..data.samples import read_samples
from ..data.synth_scenes import OMNI3D_DIR, SynthConfig, write_synth
from ..errors import MocaError
from ..metrics import METRIC_TABLE
from ..model.backbone import make_random_original_checkpoint
from ..recipe_loader import load_sections, unknown_name

RECIPE = "demo"
PARTS = ("synth", "prepared", "dinov3_vit_tiny.pth", "features", "train", "eval", "predict")


@dataclass
class DemoConfig:
    """`demo.KEY=VALUE` overrides: the parts of the demo that are not a stage's recipe section."""

    images: int = 500           # synthetic images over all sources and splits
    backbone_depth: int = 2     # the random DINOv3 ViT's blocks and heads (its width is model.feature_channels)
    backbone_heads: int = 2


@dataclass(frozen=True)
class DemoSize:
    demo: tuple[str, ...]       # demo.* overrides
    train: tuple[str, ...]      # overrides on top of the demo recipe


FULL = DemoSize(demo=(), train=())
# CI: the same chain, smaller; it runs end to end but is not expected to learn much.
QUICK = DemoSize(demo=("demo.images=60",), train=("train.epochs=2", "train.epoch_length=96", "train.val_samples=32"))


def _split_overrides(overrides: list[str], train_sections) -> dict[str, list[str]]:
    """key=value overrides by who reads them: `demo`, `prepare`, `eval`, or the train recipe."""
    groups: dict[str, list[str]] = {"demo": [], "prepare": [], "eval": [], "train": []}
    for pair in overrides:
        section = pair.split("=", 1)[0].split(".", 1)[0]
        if section in ("demo", "prepare", "eval"):
            groups[section].append(pair)
        elif section in train_sections:
            groups["train"].append(pair)
        else:
            known = ["demo", "prepare", "eval", *train_sections]
            raise MocaError(f"override '{pair}': {unknown_name('section', section, known)}")
    return groups


def _clear(out: Path) -> None:
    """Remove an earlier demo's artifacts (so `make demo` runs again); refuse a folder holding anything else."""
    if not out.exists():
        return
    present = list(out.iterdir())
    # `<file>.sha256` is the checksum cache of the backbone file (artifacts.cached_sha256), `<part>.lock`
    # the lock a stage held on its --out (artifacts.out_lock).
    foreign = [p.name for p in present if p.name.removesuffix(".sha256").removesuffix(LOCK_SUFFIX) not in PARTS]
    if foreign:
        raise MocaError(f"{out}: holds {foreign[0]}, which the demo did not write; choose another --out")
    for p in present:
        shutil.rmtree(p) if p.is_dir() else p.unlink()


def _pick_image(prepared: Path) -> tuple[Path, np.ndarray, np.ndarray]:
    """The test image with the most evaluated boxes: its path, the boxes (px) and K."""
    samples = read_samples(prepared, split="test")
    counts = np.bincount(samples.image_index, minlength=samples.num_images)
    image = int(np.argmax(counts))
    rows = np.flatnonzero(samples.image_index == image)
    return Path(samples.images_root) / str(samples.file_path[image]), samples.box_px[rows], samples.K[rows[0]]


def _final_table(metrics: dict, timings: dict):
    from rich.table import Table

    table = Table(title=f"moca3d demo — test split, {metrics['total']['n']} boxes")
    cols = [(k, f"{METRIC_TABLE[k].column(' ')} {METRIC_TABLE[k].arrow()}")
            for k in ("pag_uv_px512", "pag_uv_px", "pag_d_pct", "nhd", "iou3d")]
    table.add_column("predictor")
    for _, label in cols:
        table.add_column(label, justify="right")
    for name, block in (("MoCA3D (demo model)", metrics["total"]),
                        (f"baseline: {metrics['baseline']['name']}", metrics["baseline"]["total"])):
        table.add_row(name, *[f"{block[k]:.3f}" for k, _ in cols])
    times = Table(title="stage times (s)")
    for name in timings:
        times.add_column(name, justify="right")
    times.add_row(*[f"{t:.1f}" for t in timings.values()])
    return table, times


def run_demo(out: Path = Path("demo_out"), quick: bool = False, seed: int = 0, *, recipe_name: str = RECIPE,
             overrides: list[str] | None = None) -> dict:
    """Run the chain into `out` with `recipe_name` (its prepare, train and eval sections); returns
    {"metrics": eval's metrics.json, "timings_s", "paths"}.

    `overrides`: key=value on top of the recipe (and of --quick's sizes), e.g. `train.epochs=12`,
    `model.d_model=96`, `demo.images=800`, `demo.backbone_depth=1`."""
    from ..stages.cache_features import FeaturesConfig, run_cache_features
    from ..stages.evaluate import EvalConfig, run_eval
    from ..stages.predict import run_predict
    from ..stages.predict_setup import PredictConfig
    from ..stages.prepare import PrepareConfig, run_prepare
    from ..stages.train import BEST_WEIGHTS, SECTIONS, load_recipe, run_train

    out = Path(out)
    size = QUICK if quick else FULL
    given = _split_overrides(list(overrides or []), SECTIONS)
    # Every override is checked before anything is removed or written.
    recipe = load_recipe(recipe_name, list(size.train) + given["train"])
    sections = load_sections(recipe_name, given["prepare"] + given["eval"],
                             {"prepare": PrepareConfig, "eval": EvalConfig, "features": FeaturesConfig})
    demo = load_sections(None, list(size.demo) + given["demo"], {"demo": DemoConfig})["demo"]
    _clear(out)
    paths = {name.split(".")[0]: out / name for name in PARTS}
    paths["backbone"] = paths.pop("dinov3_vit_tiny")
    timings: dict[str, float] = {}

    def stage(name: str, step: int):
        log(f"\n[{step}/6] {name}")
        return time.perf_counter()

    t0 = t = stage(f"synth: {demo.images} images", 1)
    write_synth(SynthConfig(images=demo.images, seed=seed), paths["synth"])
    timings["synth"] = time.perf_counter() - t

    t = stage("prepare", 2)
    run_prepare(sections["prepare"], [paths["synth"] / OMNI3D_DIR], paths["synth"], paths["prepared"],
                letterbox_px=recipe.model.input_size, source=f"recipe {recipe_name}")
    timings["prepare"] = time.perf_counter() - t

    t = stage("cache-features (a small random DINOv3 in the original .pth layout)", 3)
    make_random_original_checkpoint(paths["backbone"], embed_dim=recipe.model.feature_channels,
                                    depth=demo.backbone_depth, num_heads=demo.backbone_heads, seed=seed)
    # fp32 and no workers: on a 2-core CPU the tiny backbone is faster without either.
    run_cache_features(paths["prepared"], paths["backbone"], paths["features"],
                       dataclasses.replace(sections["features"], batch_size=8, num_workers=0, dtype="fp32",
                                           device="cpu"))
    timings["cache-features"] = time.perf_counter() - t

    t = stage(f"train (recipe {recipe_name})", 4)
    run_train(recipe, paths["prepared"], paths["features"], paths["train"])
    timings["train"] = time.perf_counter() - t

    t = stage("eval (test split)", 5)
    checkpoint = paths["train"] / BEST_WEIGHTS
    metrics = run_eval(sections["eval"], paths["prepared"], paths["eval"], checkpoint=checkpoint,
                       features=paths["features"])
    timings["eval"] = time.perf_counter() - t

    t = stage("predict (a test image, held out from training, with its K)", 6)
    image, boxes, K = _pick_image(paths["prepared"])
    predict_cfg = dataclasses.replace(load_sections(recipe_name, None, {"predict": PredictConfig})["predict"],
                                      device="cpu", dtype="fp32", heatmaps=True, control=True,
                                      min_box_area_px=sections["prepare"].min_area_px)
    run_predict(predict_cfg, [image], paths["predict"],
                checkpoint=checkpoint, backbone=paths["backbone"], boxes=boxes.tolist(), K=K.astype(np.float64))
    timings["predict"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0

    for table in _final_table(metrics, timings):
        print_table(table)
    log(f"overlay: {paths['predict'] / 'overlay.png'}\n"
        f"chain:   moca3d status {paths['predict']}   (and {paths['eval']})")
    return {"metrics": metrics, "timings_s": timings, "paths": {k: str(v) for k, v in paths.items()}}
