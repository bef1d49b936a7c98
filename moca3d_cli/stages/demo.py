"""`moca3d demo`: the whole chain on synthetic data, on a CPU, in minutes.

synth -> prepare -> cache-features -> train -> eval -> predict, each stage called as a user would
(same functions as the commands, recipe `pipelines/demo.yaml`), every artifact kept under one
folder so `moca3d status DIR/eval` or `DIR/predict` shows the chain:

  DIR/synth/        Omni3D-layout synthetic dataset (JSONs + JPEGs)
  DIR/prepared/     moca3d prepare (box_fill projected, as the demo recipe says)
  DIR/dinov3_vit_tiny.pth   the backbone, in the original DINOv3 hub .pth layout, read through the
                    real loader: by default the shipped tiny ViT that `moca3d pretrain-backbone` trained
                    on our own renders (seed 1000; not DINOv3), with `demo.backbone=random` a random one
  DIR/features/     moca3d cache-features
  DIR/eval_shipped/ moca3d eval of the shipped demo model (`moca3d train-demo-model`, trained for hours on
                    scenes of seed 1001) on the test split, before fine-tuning (demo.init=shipped)
  DIR/train/        moca3d train --recipe demo: fine-tunes the shipped model on this seed's train split
                    (demo.init=shipped, the default) or trains from scratch (demo.init=none)
  DIR/eval/         moca3d eval on the test split (the final model and the baselines)
  DIR/predict/      moca3d predict on a test image (held out from training) with its K

MoCA3D reads a frozen pretrained backbone whose features already carry geometry; the shipped one
learnt the synthetic scenes' geometry (never the demo's scenes: `--seed` is below 1000, its scenes'
seed 1000), so the numbers say nothing about DINOv3 itself.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from pathlib import Path

import numpy as np

from ..artifacts import LOCK_SUFFIX
from ..commands import load
from ..config.demo import MIN_SEED, DemoConfig
from ..console import PlainTable, log, print_table
from ..data.samples import read_samples
from ..data.synth_scenes import OMNI3D_DIR, SynthConfig, write_synth
from ..errors import MocaError
from ..metrics import DEMO, shown
from ..model.random_backbone import make_random_original_checkpoint
from .demo_model import shipped_model
from .pretrain_backbone import shipped_backbone

RECIPE = "demo"
PARTS = ("synth", "prepared", "dinov3_vit_tiny.pth", "features", "eval_shipped", "train", "eval", "predict")
# CI: the same chain, smaller; it runs end to end but is not expected to learn much.
QUICK = ("demo.images=60", "train.epochs=2", "train.epoch_length=96", "train.val_samples=32")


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


def _final_table(metrics: dict, shipped: dict | None, timings: dict):
    table = PlainTable(title=f"moca3d demo — test split, {metrics['total']['n']} boxes")
    cols = [(m.key, f"{m.column(' ')} {m.arrow()}") for m in shown(DEMO)]
    table.add_column("predictor")
    for _, label in cols:
        table.add_column(label, justify="right")
    rows = [(f"baseline: {name}", block["total"]) for name, block in metrics["baselines"].items()]
    if shipped is not None:
        rows += [("shipped demo model, before fine-tuning", shipped["total"]),
                 ("MoCA3D, fine-tuned (final)", metrics["total"])]
    else:
        rows.append(("MoCA3D, trained from scratch (final)", metrics["total"]))
    for name, block in rows:
        table.add_row(name, *[f"{block[k]:.3f}" for k, _ in cols])
    times = PlainTable(title="stage times (s)")
    for name in timings:
        times.add_column(name, justify="right")
    times.add_row(*[f"{t:.1f}" for t in timings.values()])
    return table, times


def write_backbone(demo: DemoConfig, model, path: Path, seed: int) -> str:
    """Write the demo's backbone to `path`: the shipped pretrained ViT or a random one; returns what it is."""
    if demo.backbone == "random":
        make_random_original_checkpoint(path, embed_dim=model.feature_channels, depth=demo.backbone_depth,
                                        num_heads=demo.backbone_heads, patch_size=model.patch_size, seed=seed)
        return f"a random DINOv3-layout ViT ({demo.backbone_depth} blocks)"
    shipped, info = shipped_backbone()
    cfg = info["config"]
    if (cfg["embed_dim"], cfg["patch_size"]) != (model.feature_channels, model.patch_size):
        raise MocaError(f"demo.backbone=pretrained: the shipped backbone has width {cfg['embed_dim']} and patch "
                        f"{cfg['patch_size']}, the recipe's model.feature_channels/patch_size are "
                        f"{model.feature_channels}/{model.patch_size} (use demo.backbone=random for other sizes)")
    shutil.copyfile(shipped, path)
    return (f"the shipped tiny ViT pretrained on our renders (seed {cfg['seed']}, sha256 {info['sha256'][:12]}; "
            f"not DINOv3)")


def _check_seed(seed: int) -> None:
    if not 0 <= seed < MIN_SEED:
        raise MocaError(f"--seed {seed}: the demo's seeds are 0..{MIN_SEED - 1} "
                        f"(seeds from {MIN_SEED} on are the pretrained backbone's scenes)")


def run_demo(out: Path = Path("demo_out"), quick: bool = False, seed: int = 0, *, recipe_name: str = RECIPE,
             overrides: list[str] | None = None) -> dict:
    """Run the chain into `out` with `recipe_name` (the sections commands.COMMANDS["demo"] lists); returns
    {"metrics": eval's metrics.json, "timings_s", "paths"}.

    `seed` (0..999) seeds the synthetic scenes and the training. `overrides`: key=value on top of the
    recipe (and of --quick's sizes), e.g. `train.epochs=12`, `model.d_model=96`, `demo.images=800`,
    `demo.backbone=random`."""
    from .train import checked_recipe

    _check_seed(seed)
    out = Path(out)
    # Every override is checked before anything is removed or written.
    sections = load("demo", recipe_name, [*(QUICK if quick else ()), *(overrides or [])], {"seed": seed})
    recipe = checked_recipe(sections, recipe_name)
    _clear(out)
    paths = {name.split(".")[0]: out / name for name in PARTS}
    paths["backbone"] = paths.pop("dinov3_vit_tiny")
    metrics, shipped, timings = _run_stages(recipe, sections, recipe_name, paths, seed)
    for table in _final_table(metrics, shipped, timings):
        print_table(table)
    log(f"overlay: {paths['predict'] / 'overlay.png'}\n"
        f"chain:   moca3d status {paths['predict']}   (and {paths['eval']})")
    return {"metrics": metrics, "shipped_metrics": shipped, "timings_s": timings,
            "paths": {k: str(v) for k, v in paths.items()}}


def _run_stages(recipe, sections: dict, recipe_name: str, paths: dict, seed: int) -> tuple[dict, dict | None, dict]:
    """synth -> prepare -> cache-features [-> eval of the shipped model] -> train -> eval -> predict; eval's
    metrics, the shipped model's (None with demo.init=none) and the stage times (s)."""
    from .cache_features import run_cache_features
    from .eval.evaluate import run_eval
    from .prepare import run_prepare
    from .train import BEST_WEIGHTS, run_train

    demo = sections["demo"]
    marks: list[tuple[str, float]] = []

    steps = len(PARTS) - 1 - (demo.init != "shipped")     # the backbone file is no step of its own

    def stage(name: str, title: str) -> None:
        log(f"\n[{len(marks) + 1}/{steps}] {title}")
        marks.append((name, time.perf_counter()))

    stage("synth", f"synth: {demo.images} images, seed {seed}")
    write_synth(SynthConfig(images=demo.images, seed=seed), paths["synth"])
    stage("prepare", "prepare")
    run_prepare(sections["prepare"], [paths["synth"] / OMNI3D_DIR], paths["synth"], paths["prepared"],
                letterbox_px=recipe.model.input_size, source=f"recipe {recipe_name}")
    stage("cache-features", "cache-features")
    log(f"backbone: {write_backbone(demo, recipe.model, paths['backbone'], seed)}")
    # fp32 and no workers: on a 2-core CPU the tiny backbone is faster without either.
    run_cache_features(paths["prepared"], paths["backbone"], paths["features"],
                       dataclasses.replace(sections["features"], batch_size=8, num_workers=0, dtype="fp32",
                                           device="cpu"))
    init, shipped = None, None
    if demo.init == "shipped":
        init, info = shipped_model()
        stage("eval_shipped", f"eval the shipped demo model (sha256 {info['sha256'][:12]}, trained on scenes of "
                                 f"seed {info['data']['seed']}) before fine-tuning")
        shipped = run_eval(sections["eval"], paths["prepared"], paths["eval_shipped"], checkpoint=init,
                           features=paths["features"])
        recipe = dataclasses.replace(recipe, train=dataclasses.replace(recipe.train, lr=demo.finetune_lr))
    stage("train", f"train (recipe {recipe_name}, " + ("fine-tuning the shipped model)" if init else "from scratch)"))
    run_train(recipe, paths["prepared"], paths["features"], paths["train"], init=init)
    stage("eval", "eval (test split)")
    checkpoint = paths["train"] / BEST_WEIGHTS
    metrics = run_eval(sections["eval"], paths["prepared"], paths["eval"], checkpoint=checkpoint,
                       features=paths["features"])
    stage("predict", "predict (a test image, held out from training, with its K)")
    _predict(sections, paths, checkpoint)
    marks.append(("end", time.perf_counter()))
    timings = {name: t1 - t0 for (name, t0), (_, t1) in zip(marks[:-1], marks[1:], strict=True)}
    timings["total"] = marks[-1][1] - marks[0][1]
    return metrics, shipped, timings


def _predict(sections: dict, paths: dict, checkpoint: Path) -> None:
    """predict on the test image with the most boxes, with its K and its boxes; every output drawn."""
    from .predict.single import run_predict

    image, boxes, K = _pick_image(paths["prepared"])
    cfg = dataclasses.replace(sections["predict"], device="cpu", dtype="fp32", heatmaps=True, control=True,
                              min_box_area_px=sections["prepare"].min_area_px)
    run_predict(cfg, [image], paths["predict"], checkpoint=checkpoint, backbone=paths["backbone"],
                boxes=boxes.tolist(), K=K.astype(np.float64))
