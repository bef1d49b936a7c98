"""The `moca3d` command line: Typer commands that parse their arguments and call a stage.

`--quiet` and `--debug` are accepted anywhere on the line (root options, and in each command's epilog). A user
error (MocaError) ends with one line on stderr and exit 1; `--debug` shows the traceback. Which recipe sections
a command reads and which flag sets which key is commands.py's table; every option is declared in cli_options.py.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer

from . import cli_options as o
from .commands import load, split_arguments
from .console import interrupted, set_quiet
from .errors import MocaError
from .text import printable

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="MoCA3D: 3D box corners from one image and a 2D box.\n\n"
                       "Stages: synth, boxfill, prepare, cache-features, train, eval, predict, demo. Tools: config "
                       "(a recipe resolved), status (an artifact's chain), model-info (a network's parts), viz (a "
                       "prepared sample), serve (an HTTP service and a page). --quiet and --debug work anywhere on "
                       "the line.")
command = app.command
_flags = {"debug": False}


def _threads(requested: Optional[int]) -> None:
    from .devices import configure_threads
    configure_threads(requested)      # imported when a command runs, not for --help


def _overrides(name: str, args: Optional[List[str]]) -> list[str]:
    return split_arguments(name, list(args or []), paths=False)[0]


@app.callback(epilog=o.EPILOG)
def _root(version: bool = o.VERSION, quiet: bool = o.QUIET, debug: bool = o.DEBUG) -> None:
    """MoCA3D command-line suite."""
    # `main` takes both flags out of the line wherever they are; these options document them and
    # serve a caller that runs `app` itself.
    if quiet:
        set_quiet(True)
    if debug:
        _flags["debug"] = True


@command("config", epilog=o.EPILOG)
def config_(recipe: str = o.CONFIG_RECIPE, overrides: Optional[List[str]] = o.CONFIG_OVERRIDES) -> None:
    """Print a recipe fully resolved (its base chain and the overrides applied) as YAML, as a run records it."""
    from .stages.recipe import run_config

    run_config(recipe, list(overrides or []))


@command(epilog=o.EPILOG)
def status(directory: Path = o.STATUS_DIR) -> None:
    """Print the chain of an artifact, whether each link is fresh and its files whole (exit 1 if not)."""
    from .stages.status import run_status

    raise typer.Exit(0 if run_status(directory) else 1)


@command(epilog=o.EPILOG)
def synth(out: Path = o.SYNTH_OUT, images: int = o.SYNTH_IMAGES, seed: int = o.SYNTH_SEED,
          overwrite: bool = o.OVERWRITE, threads: Optional[int] = o.THREADS) -> None:
    """Write a synthetic dataset in the Omni3D layout (rendered cuboids, every annotation field filled)."""
    _threads(threads)
    from .data.synth_scenes import SynthConfig
    from .stages.synth import run_synth

    run_synth(SynthConfig(images=images, seed=seed), out, overwrite=overwrite)


@command(epilog=o.EPILOG)
def prepare(omni3d: List[Path] = o.omni3d(...), images_root: Path = o.images_root(...), out: Path = o.PREPARE_OUT,
            box_fill: Optional[str] = o.BOX_FILL, sam2: Optional[Path] = o.SAM2,
            splits: Optional[List[str]] = o.SPLITS, recipe: str = o.RECIPE, device: Optional[str] = o.DEVICE,
            boxes: Optional[Path] = o.PREPARE_BOXES, overwrite: bool = o.OVERWRITE,
            overrides: Optional[List[str]] = o.overrides("prepare"), threads: Optional[int] = o.THREADS) -> None:
    """Filter, project and order Omni3D annotations into prepared/ (annotations, samples.h5, report)."""
    _threads(threads)
    from .stages.prepare import run_prepare

    cfg = load("prepare", recipe, _overrides("prepare", overrides),
               {"box_fill": box_fill, "boxes": boxes, "sam2": sam2, "device": device, "splits": splits or None})
    run_prepare(cfg["prepare"], omni3d, images_root, out, letterbox_px=cfg["model.input_size"], boxes=boxes,
                overwrite=overwrite, source=f"recipe {recipe}")


@command(epilog=o.EPILOG)
def boxfill(omni3d: Optional[List[Path]] = o.omni3d(None), images_root: Optional[Path] = o.images_root(None),
            sam2: Optional[Path] = o.SAM2, out: Path = o.BOXFILL_OUT, sam2_config: Optional[Path] = o.SAM2_CONFIG,
            device: Optional[str] = o.DEVICE, splits: Optional[List[str]] = o.SPLITS,
            shard: Optional[str] = o.SHARD, resume: bool = o.BOXFILL_RESUME, dry_run: bool = o.DRY_RUN,
            merge: bool = o.BOXFILL_MERGE) -> None:
    """Complete missing bbox2D_tight boxes with SAM2 into a versioned boxes/ artifact (for prepare --boxes)."""
    from .stages.boxfill import run_boxfill_command

    run_boxfill_command(omni3d, images_root, sam2, out, device=device, sam2_config=sam2_config, splits=splits,
                        shard=shard, resume=resume, dry_run=dry_run, merge_only=merge)


@command(epilog=o.EPILOG)
def train(prepared: Path = o.PREPARED, features: Path = o.TRAIN_FEATURES, out: Optional[Path] = o.TRAIN_OUT,
          recipe: Optional[str] = o.TRAIN_RECIPE, init: Optional[Path] = o.TRAIN_INIT,
          resume: bool = o.TRAIN_RESUME, device: Optional[str] = o.DEVICE,
          stop_after: Optional[int] = o.STOP_AFTER, overrides: Optional[List[str]] = o.overrides("train"),
          threads: Optional[int] = o.THREADS) -> None:
    """Train MoCA3D on cached features; under torchrun --nproc-per-node K it runs DDP."""
    _threads(threads)
    from .stages.train import run_train_command

    run_train_command(recipe, _overrides("train", overrides), {"device": device}, out, prepared=prepared,
                      features=features, init=init, resume=resume, stop_after=stop_after)


@command("cache-features", epilog=o.EPILOG)
def cache_features(prepared: Optional[Path] = o.FEATURES_PREPARED, backbone: Optional[Path] = o.FEATURES_BACKBONE,
                   out: Path = o.FEATURES_OUT, device: Optional[str] = o.DEVICE,
                   batch_size: Optional[int] = o.BATCH_SIZE, dtype: Optional[str] = o.DTYPE,
                   shard: Optional[str] = o.SHARD, resume: bool = o.FEATURES_RESUME,
                   skip_bad_images: bool = o.SKIP_BAD, dry_run: bool = o.DRY_RUN, merge: bool = o.FEATURES_MERGE,
                   recipe: str = o.RECIPE, overrides: Optional[List[str]] = o.overrides("cache-features"),
                   threads: Optional[int] = o.THREADS) -> None:
    """Cache frozen DINOv3 features of every image of a prepared artifact (HDF5, one row per image)."""
    _threads(threads)
    from .stages.cache_features import run_cache_features_command

    cfg = load("cache-features", recipe, _overrides("cache-features", overrides),
               {"device": device, "batch_size": batch_size, "dtype": dtype, "skip_bad_images": skip_bad_images or None})
    run_cache_features_command(cfg["features"], prepared, backbone, out, shard=shard, resume=resume,
                               dry_run=dry_run, merge_only=merge)


@command("model-info", epilog=o.EPILOG)
def model_info(args: Optional[List[str]] = o.INFO_ARGS, recipe: Optional[str] = o.INFO_RECIPE) -> None:
    """Print the network's parts with their parameter counts (default: the paper's model)."""
    from .stages.model_info import run_model_info

    overrides, checkpoints = split_arguments("model-info", list(args or []), paths=True)
    run_model_info(checkpoints, overrides, recipe=recipe)


@command("eval", epilog=o.EPILOG)
def eval_(prepared: Path = o.EVAL_PREPARED, out: Path = o.EVAL_OUT, checkpoint: Optional[Path] = o.EVAL_CHECKPOINT,
          features: Optional[Path] = o.EVAL_FEATURES, predictions: Optional[List[Path]] = o.EVAL_PREDICTIONS,
          predictions_format: str = o.EVAL_FORMAT, export: Optional[str] = o.EVAL_EXPORT, ap: bool = o.EVAL_AP,
          split: Optional[str] = o.EVAL_SPLIT, device: Optional[str] = o.DEVICE, recipe: str = o.RECIPE,
          overwrite: bool = o.OVERWRITE, overrides: Optional[List[str]] = o.overrides("eval"),
          threads: Optional[int] = o.THREADS) -> None:
    """Score a checkpoint or a predictions file: PAG_uv, PAG_d, NHD, IoU3D per dataset and pooled."""
    _threads(threads)
    from .stages.eval.evaluate import run_eval

    cfg = load("eval", recipe, _overrides("eval", overrides), {"split": split, "device": device})
    run_eval(cfg["eval"], prepared, out, checkpoint=checkpoint, features=features, predictions=predictions,
             format=predictions_format, export=export, overwrite=overwrite, nhead=cfg["model.nhead"], ap=ap)


@command(epilog=o.EPILOG)
def compare(args: List[str] = o.COMPARE_RUNS, out: Optional[Path] = o.COMPARE_OUT,
            baseline: bool = o.COMPARE_BASELINE, label: Optional[List[str]] = o.COMPARE_LABEL,
            recipe: str = o.RECIPE, overwrite: bool = o.OVERWRITE) -> None:
    """Several eval runs in the paper's Table 1 / Table 2 layout, best and second best marked."""
    from .stages.eval.compare import run_compare

    overrides, runs = split_arguments("compare", list(args), paths=True)
    run_compare(runs, out, baseline=baseline, overwrite=overwrite, labels=label,
                cfg=load("compare", recipe, overrides)["compare"])


@command(epilog=o.EPILOG)
def predict(args: List[str] = o.PREDICT_ARGS, box: Optional[List[str]] = o.BOX, boxes: Optional[Path] = o.PREDICT_BOXES,
            detections: Optional[Path] = o.DETECTIONS, min_score: Optional[float] = o.MIN_SCORE,
            categories: Optional[str] = o.CATEGORIES, K: Optional[str] = o.K, checkpoint: str = o.PREDICT_CHECKPOINT,
            backbone: str = o.PREDICT_BACKBONE, out: Path = o.PREDICT_OUT, overlays: bool = o.OVERLAYS,
            heatmaps: bool = o.HEATMAPS, control: bool = o.CONTROL, resume: bool = o.PREDICT_RESUME,
            ignore_exif: bool = o.IGNORE_EXIF, device: Optional[str] = o.DEVICE, dtype: Optional[str] = o.DTYPE,
            batch_size: Optional[int] = o.PREDICT_BATCH_SIZE, recipe: str = o.RECIPE, overwrite: bool = o.OVERWRITE,
            threads: Optional[int] = o.THREADS) -> None:
    """Corners, depths and a 3D box for each 2D box: one image, folders, or a video with a detector's boxes."""
    _threads(threads)
    from .recipe_loader import parse_value
    from .stages.predict.single import run_predict_command

    overrides, inputs = split_arguments("predict", args, paths=True)
    flags = {"device": device, "dtype": dtype, "batch_size": batch_size, "min_score": min_score,
             "categories": None if categories is None else parse_value(f"[{categories}]"),
             **{k: v or None for k, v in (("overlays", overlays), ("heatmaps", heatmaps), ("control", control),
                                          ("ignore_exif", ignore_exif))}}
    run_predict_command(load("predict", recipe, overrides, flags), inputs, out, checkpoint=checkpoint,
                        backbone=backbone, box=box or [], boxes=boxes, detections=detections, K=K, resume=resume,
                        overwrite=overwrite)


@command(epilog=o.EPILOG)
def viz(prepared: Path = o.VIZ_PREPARED, ann_id: int = o.VIZ_ANN, out: Optional[Path] = o.VIZ_OUT) -> None:
    """Draw a prepared sample: image, GT cuboid and canonical corner indices, box, and its letterbox."""
    from .stages.viz import run_viz

    run_viz(prepared, ann_id, out or Path(f"viz_ann{ann_id}.png"))


@command(epilog=o.EPILOG)
def demo(out: Path = o.DEMO_OUT, quick: bool = o.DEMO_QUICK, recipe: str = o.DEMO_RECIPE,
         seed: int = o.DEMO_SEED,
         threads: Optional[int] = o.THREADS,
         overrides: Optional[List[str]] = o.overrides("demo", "; demo.images=N, demo.backbone=pretrained|random, "
                                                              "demo.backbone_depth=N, demo.backbone_heads=N")) -> None:
    """The whole chain on synthetic data on a CPU: synth, prepare, cache-features, train, eval, predict."""
    _threads(threads)
    from .stages.demo import run_demo

    run_demo(out, quick=quick, seed=seed, recipe_name=recipe, overrides=list(overrides or []))


@command("pretrain-backbone", epilog=o.EPILOG)
def pretrain_backbone(out: Path = o.opt(Path("demo_backbone"), "--out", "Folder for backbone.pth and report.json."),
                      quick: bool = o.TINY_QUICK,
                      recipe: str = o.recipe("demo", "demo"), threads: Optional[int] = o.THREADS,
                      overrides: Optional[List[str]] = o.overrides("pretrain-backbone")) -> None:
    """Train the demo's tiny DINOv3-layout ViT on synthetic renders (seed >= 1000; not DINOv3): OUT/backbone.pth."""
    _threads(threads)
    from .stages.pretrain_backbone import run_pretrain_command

    run_pretrain_command(out, quick=quick, recipe=recipe, overrides=list(overrides or []))


@command("train-demo-model", epilog=o.EPILOG)
def train_demo_model(out: Path = o.DEMO_MODEL_OUT, resume: bool = o.TRAIN_RESUME, quick: bool = o.TINY_QUICK,
                     recipe: str = o.recipe("demo_model", "demo_model"), threads: Optional[int] = o.THREADS,
                     overrides: Optional[List[str]] = o.overrides("train-demo-model")) -> None:
    """Train the network `moca3d demo` fine-tunes, for hours, on synthetic scenes of seeds >= 1000 (resumable)."""
    _threads(threads)
    from .stages.demo_model import run_demo_model

    run_demo_model(out, resume=resume, quick=quick, recipe_name=recipe, overrides=list(overrides or []))


@command(epilog=o.EPILOG)
def serve(checkpoint: str = o.PREDICT_CHECKPOINT, backbone: str = o.PREDICT_BACKBONE, host: Optional[str] = o.HOST,
          port: Optional[int] = o.PORT, token: Optional[str] = o.TOKEN, no_auth: bool = o.NO_AUTH,
          workers: Optional[int] = o.WORKERS, device: Optional[str] = o.DEVICE, recipe: str = o.RECIPE,
          overrides: Optional[List[str]] = o.overrides("serve"), threads: Optional[int] = o.THREADS,
          allowed_host: Optional[List[str]] = o.ALLOWED_HOST) -> None:
    """A local HTTP service and a page: POST an image and 2D boxes, get corners, depths, cuboids (docs/serve.md)."""
    from .stages.serve import run_serve

    cfg = load("serve", recipe, _overrides("serve", overrides),
               {"host": host, "port": port, "workers": workers, "device": device, "threads": threads})
    run_serve(cfg["serve"], checkpoint, backbone, token=token, no_auth=no_auth, recipe=recipe,
              allowed_hosts=allowed_host)


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    _flags["debug"] = "--debug" in args
    set_quiet("--quiet" in args or "-q" in args)
    args = [a for a in args if a not in ("--debug", "--quiet", "-q")]
    try:
        rc = app(args=args, prog_name="moca3d", standalone_mode=False)
        if rc == 130:           # Typer answers Ctrl-C with 130, having said nothing
            print(interrupted(args), file=sys.stderr)
    except KeyboardInterrupt:
        print(interrupted(args), file=sys.stderr)
        return 130
    except (MocaError, OSError) as exc:      # a user's error, or a file system's that says which file
        from .artifacts.writers import filesystem_error

        line = str(exc) if isinstance(exc, MocaError) else filesystem_error(exc)
        if line is None or _flags["debug"]:
            raise
        print(f"error: {printable(line)}", file=sys.stderr)
        return 1
    except typer.Exit as exc:
        return exc.exit_code
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 1
    except Exception as exc:
        # Usage errors are click exceptions (Typer may vendor click), recognised by their interface.
        if hasattr(exc, "show") and hasattr(exc, "exit_code") and not _flags["debug"]:
            exc.show()
            return exc.exit_code
        if type(exc).__name__ == "Abort":
            return 1
        raise
    return rc if isinstance(rc, int) else 0


if __name__ == "__main__":
    sys.exit(main())
