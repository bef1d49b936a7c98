"""The `moca3d` command line: thin Typer commands that parse, validate and call a stage.

`--quiet` and `--debug` are accepted anywhere on the command line (documented as root options and in
each command's epilog). A user error (MocaError) ends with one line on stderr and exit 1; `--debug`
shows the traceback. Every command with settings takes `--recipe` and `section.key=value` overrides
of the recipe sections it reads (`COMMAND_SECTIONS`); `moca3d config RECIPE` prints a recipe resolved.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer

from . import __version__
from .console import set_quiet
from .errors import MocaError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="MoCA3D: 3D box corners from one image and a 2D box.\n\n"
                       "Stages: synth, boxfill, prepare, cache-features, train, eval, predict, demo. Tools: config "
                       "(a recipe resolved), status (an artifact's chain), model-info (a network's parts), viz (a "
                       "prepared sample). --quiet and --debug work anywhere on the line.")

_flags = {"debug": False}

# The recipe sections each command reads: its overrides must name one of them, its --help lists them.
COMMAND_SECTIONS = {
    "prepare": ("prepare", "model"),   # model.input_size: the letterbox side
    "cache-features": ("features",),   # the letterbox side: the prepared artifact's
    "train": ("model", "loss", "train", "aug", "cube", "cube_loss"),
    "eval": ("eval",),
    "predict": ("predict", "prepare"),   # prepare.min_area_px: the smallest box training saw
    "demo": ("prepare", "model", "loss", "train", "aug", "cube", "cube_loss", "eval"),
    "model-info": ("model",),
}
EPILOG = "Global options (anywhere on the line): --quiet / -q silences progress bars, logs and tables; --debug " \
         "shows the traceback of an error."


def _overrides_help(command: str) -> str:
    sections = COMMAND_SECTIONS[command]
    return f"section.KEY=VALUE overrides of the recipe sections {', '.join(sections)} (e.g. {sections[0]}.KEY=VALUE)"


def _architecture_overrides(overrides: list[str], section: str) -> list[str]:
    """eval and predict run a checkpoint's own network; `model.nhead=N` alone is read, as `SECTION.nhead`,
    for a checkpoint that records no config (its tensor shapes do not tell the head count)."""
    out = []
    for pair in overrides:
        key = pair.split("=", 1)[0]
        if key == "model.nhead":
            out.append(f"{section}.nhead={pair.split('=', 1)[1]}")
        elif key.startswith("model."):
            raise MocaError(f"override '{pair}': {section} runs the checkpoint's own network; only model.nhead "
                            f"(for a checkpoint that records no config) may be given")
        else:
            out.append(pair)
    return out


def _recipe_help(default: str) -> str:
    return f"Recipe: a name in pipelines/ or a YAML path (default {default}; `moca3d config NAME` prints it)."

DEVICE_OPTION = typer.Option(None, "--device", help="cpu, cuda or cuda:N (default: CUDA if available).")
# One definition for every stage; `_threads(threads)` is each stage's first line.
THREADS_OPTION = typer.Option(None, "--threads", min=1,
                              help="CPU threads for torch (default: OMP_NUM_THREADS if set, else this process's "
                                   "cores not busy with other processes, shared among torchrun's local processes).")


def _threads(requested: Optional[int]) -> None:
    from .devices import configure_threads

    configure_threads(requested)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"moca3d {__version__}")
        raise typer.Exit()


@app.callback(epilog=EPILOG)
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Print the version and exit."),
          quiet: bool = typer.Option(False, "--quiet", "-q",
                                     help="No progress bars, logs or tables (errors still print)."),
          debug: bool = typer.Option(False, "--debug", help="Show the traceback of an error.")) -> None:
    """MoCA3D command-line suite."""
    # `main` takes both flags out of the line wherever they are; these options document them and
    # serve a caller that runs `app` itself.
    if quiet:
        set_quiet(True)
    if debug:
        _flags["debug"] = True


@app.command("config", epilog=EPILOG)
def config_(recipe: str = typer.Argument("omni3d_paper", help=_recipe_help("omni3d_paper")),
            overrides: Optional[List[str]] = typer.Argument(None, help="section.KEY=VALUE overrides of any section.")
            ) -> None:
    """Print a recipe fully resolved (its base chain and the overrides applied) as YAML: every section,
    as a run records it."""
    from .stages.recipe import run_config

    run_config(recipe, list(overrides or []))


@app.command(epilog=EPILOG)
def status(directory: Path = typer.Argument(...,
                                            help="An artifact directory (prepared, features, train, eval or "
                                                 "predict).")) -> None:
    """Print the chain of an artifact, whether each link is fresh and whether its files are whole
    (exit 1 if not)."""
    from .stages.status import run_status

    if not run_status(directory):
        raise typer.Exit(1)


@app.command(epilog=EPILOG)
def synth(out: Path = typer.Argument(..., help="Output folder: Omni3D/<Source>_<split>.json and the images."),
          images: int = typer.Option(1000, "--images", min=1, help="Number of images over all sources and splits."),
          seed: int = typer.Option(0, "--seed", help="Random seed; the same seed gives the same dataset."),
          overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing OUT."),
          threads: Optional[int] = THREADS_OPTION) -> None:
    """Write a synthetic dataset in the Omni3D layout (rendered cuboids, every annotation field filled)."""
    _threads(threads)
    from .data.synth_scenes import SynthConfig
    from .stages.synth import run_synth

    run_synth(SynthConfig(images=images, seed=seed), out, overwrite=overwrite)


@app.command(epilog=EPILOG)
def prepare(omni3d: List[Path] = typer.Option(..., "--omni3d",
                                              help="Omni3D JSON files or folders of <Source>_<split>.json "
                                                   "(repeatable)."),
            images_root: Path = typer.Option(..., "--images-root",
                                             help="Folder that the images' file_path is relative to."),
            out: Path = typer.Option(..., "--out", help="Output prepared/ folder."),
            box_fill: Optional[str] = typer.Option(None, "--box-fill",
                                                   help="Missing bbox2D_tight: none | projected | sam2 (default: the "
                                                        "recipe's)."),
            sam2: Optional[Path] = typer.Option(None, "--sam2",
                                                help="SAM2 checkpoint for --box-fill sam2 (.pt or Hugging Face "
                                                     "folder)."),
            splits: Optional[List[str]] = typer.Option(None, "--splits",
                                                       help="Splits to prepare (repeatable; default: the recipe's)."),
            recipe: str = typer.Option("omni3d_paper", "--recipe", help=_recipe_help("omni3d_paper")),
            device: Optional[str] = typer.Option(None, "--device",
                                                 help="Device for SAM2 (default: CUDA if available)."),
            boxes: Optional[Path] = typer.Option(None, "--boxes",
                                                 help="boxes/ folder from moca3d boxfill for the same annotation "
                                                      "files (implies --box-fill sam2)."),
            overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
            overrides: Optional[List[str]] = typer.Argument(None, help=_overrides_help("prepare")),
            threads: Optional[int] = THREADS_OPTION) -> None:
    """Filter, project and order Omni3D annotations into prepared/ (annotations, samples.h5, report)."""
    _threads(threads)
    from .recipe_loader import load_sections
    from .stages.prepare import PrepareConfig, run_prepare

    if boxes is not None and box_fill is None:
        box_fill = "sam2"
    given = [f"prepare.box_fill={box_fill}"] if box_fill is not None else []
    if sam2 is not None:
        given.append(f"prepare.sam2_checkpoint={sam2}")
    if device is not None:
        given.append(f"prepare.device={device}")
    if splits:
        given.append(f"prepare.splits=[{','.join(splits)}]")
    sections = load_sections(recipe, given + list(overrides or []), {"prepare": PrepareConfig},
                             keys={"model.input_size": int})
    run_prepare(sections["prepare"], omni3d, images_root, out, letterbox_px=sections["model.input_size"],
                boxes=boxes, overwrite=overwrite, source=f"recipe {recipe}")


@app.command(epilog=EPILOG)
def boxfill(omni3d: Optional[List[Path]] = typer.Option(None, "--omni3d",
                                                        help="Omni3D JSON files or folders of "
                                                             "<Source>_<split>.json (repeatable)."),
            images_root: Optional[Path] = typer.Option(None, "--images-root",
                                                       help="Folder that the images' file_path is relative to."),
            sam2: Optional[Path] = typer.Option(None, "--sam2", help="SAM2 checkpoint (.pt or Hugging Face folder)."),
            out: Path = typer.Option(..., "--out", help="Output boxes/ folder (with --merge: the folder of shards)."),
            sam2_config: Optional[Path] = typer.Option(None, "--sam2-config",
                                                       help="Config YAML of an original checkpoint, read as plain "
                                                            "YAML (default: <stem>.yaml beside it, if any)."),
            device: Optional[str] = typer.Option(None, "--device",
                                                 help="cpu, cuda or cuda:N (default: CUDA if available; under "
                                                      "torchrun the local rank's GPU)."),
            splits: Optional[List[str]] = typer.Option(None, "--splits", help="Splits to complete (default: all)."),
            shard: Optional[str] = typer.Option(None, "--shard",
                                                help="I/N: complete slice I of N of the images (default under "
                                                     "torchrun: RANK/WORLD_SIZE)."),
            resume: bool = typer.Option(False, "--resume", help="Continue a killed run after its last finished "
                                                                "image."),
            dry_run: bool = typer.Option(False, "--dry-run",
                                         help="Time SAM2 on a few images and print the estimate; write nothing."),
            merge: bool = typer.Option(False, "--merge", help="Join the complete shards in --out into boxes.h5.")
            ) -> None:
    """Complete missing bbox2D_tight boxes with SAM2 into a versioned boxes/ artifact (for prepare --boxes)."""
    from .stages.boxfill import BoxfillConfig, run_boxfill
    from .stages.boxfill import merge as merge_shards
    from .stages.cache_features import parse_shard

    if merge:
        merge_shards(out)
        return
    if not omni3d or images_root is None or sam2 is None:
        raise typer.BadParameter("--omni3d, --images-root and --sam2 are required (except with --merge)")
    cfg = BoxfillConfig(device=device, sam2_config=str(sam2_config) if sam2_config else None)
    if splits:
        cfg.splits = list(splits)
    run_boxfill(cfg, omni3d, images_root, sam2, out, shard=parse_shard(shard), resume=resume, dry_run=dry_run)


@app.command(epilog=EPILOG)
def train(prepared: Path = typer.Option(..., "--prepared", help="prepared/ folder (moca3d prepare)."),
          features: Path = typer.Option(..., "--features",
                                        help="features/ folder of that prepared artifact (moca3d cache-features)."),
          out: Optional[Path] = typer.Option(None, "--out",
                                             help="Run folder (default: runs/train/<recipe>, numbered if taken)."),
          recipe: Optional[str] = typer.Option(None, "--recipe",
                                               help=_recipe_help("omni3d_paper; with --resume, the run's "
                                                                 "config.yaml")),
          init: Optional[Path] = typer.Option(None, "--init",
                                              help="Start from these weights (any checkpoint load_model accepts, or a "
                                                   "Hub id ORG/NAME[:FILE])."),
          resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last checkpoint."),
          device: Optional[str] = DEVICE_OPTION,
          stop_after: Optional[int] = typer.Option(None, "--stop-after", min=1,
                                                   help="Stop after this many epochs of this invocation (continue "
                                                        "later with --resume)."),
          overrides: Optional[List[str]] = typer.Argument(None, help=_overrides_help("train")),
          threads: Optional[int] = THREADS_OPTION) -> None:
    """Train MoCA3D on cached features; under torchrun --nproc-per-node K it runs DDP."""
    _threads(threads)
    from .hub import resolve_checkpoint
    from .stages.train import default_out, load_recipe, resume_recipe, run_train

    given = ([f"train.device={device}"] if device is not None else []) + list(overrides or [])
    if resume:
        if out is None:
            raise MocaError("--resume: name the run to continue with --out DIR")
        cfg = load_recipe(recipe, given) if recipe is not None else resume_recipe(out, given)
    else:
        cfg = load_recipe(recipe or "omni3d_paper", given)
        out = out or default_out(recipe or "omni3d_paper")
    run_train(cfg, prepared, features, out, init=None if init is None else resolve_checkpoint(init), resume=resume,
              stop_after=stop_after)


@app.command("cache-features", epilog=EPILOG)
def cache_features(prepared: Optional[Path] = typer.Option(None, "--prepared",
                                                           help="prepared/ folder (moca3d prepare)."),
                   backbone: Optional[Path] = typer.Option(None, "--backbone",
                                                           help="DINOv3 checkpoint: the original .pth, a Hugging "
                                                                "Face folder, or a Hub id ORG/NAME."),
                   out: Path = typer.Option(..., "--out",
                                            help="Output features/ folder (with --merge: the folder of shards)."),
                   device: Optional[str] = DEVICE_OPTION,
                   batch_size: Optional[int] = typer.Option(None, "--batch-size", min=1,
                                                            help="Images per forward (default: 1 on CPU, 16 on CUDA)."),
                   dtype: Optional[str] = typer.Option(None, "--dtype",
                                                       help="auto | bf16 | fp16 | fp32 compute (default auto: bf16 "
                                                            "where native)."),
                   shard: Optional[str] = typer.Option(None, "--shard",
                                                       help="I/N: compute slice I of N (default under torchrun: "
                                                            "RANK/WORLD_SIZE)."),
                   resume: bool = typer.Option(False, "--resume",
                                               help="Continue a killed or failed run without recomputing finished "
                                                    "images."),
                   skip_bad_images: bool = typer.Option(False, "--skip-bad-images",
                                                        help="Skip unreadable images (counted in the manifest) instead "
                                                             "of failing."),
                   dry_run: bool = typer.Option(False, "--dry-run",
                                                help="Print the image count, bytes on disk and a time estimate; write "
                                                     "nothing."),
                   merge: bool = typer.Option(False, "--merge",
                                              help="Join the complete shards in --out into features.h5."),
                   recipe: str = typer.Option("omni3d_paper", "--recipe", help=_recipe_help("omni3d_paper")),
                   overrides: Optional[List[str]] = typer.Argument(None,
                                                                   help=_overrides_help("cache-features")),
                   threads: Optional[int] = THREADS_OPTION) -> None:
    """Cache frozen DINOv3 features of every image of a prepared artifact (HDF5, one row per image)."""
    _threads(threads)
    from .hub import resolve_backbone
    from .recipe_loader import load_sections
    from .stages.cache_features import FeaturesConfig, parse_shard, run_cache_features
    from .stages.cache_features import merge as merge_shards

    given = [f"features.{k}={v}" for k, v in (("device", device), ("batch_size", batch_size), ("dtype", dtype))
             if v is not None]
    if skip_bad_images:
        given.append("features.skip_bad_images=true")
    cfg = load_sections(recipe, given + list(overrides or []), {"features": FeaturesConfig})["features"]
    if merge:
        merge_shards(out)
        return
    if prepared is None or backbone is None:
        raise typer.BadParameter("--prepared and --backbone are required (except with --merge)")
    run_cache_features(prepared, resolve_backbone(backbone), out, cfg, shard=parse_shard(shard), resume=resume,
                       dry_run=dry_run)


@app.command("model-info", epilog=EPILOG)
def model_info(args: Optional[List[str]] = typer.Argument(None, metavar="[CKPT] [model.KEY=VALUE ...]",
                                                          help="A checkpoint (ours or the reference's) and/or "
                                                               "model.KEY=VALUE overrides."),
               recipe: Optional[str] = typer.Option(None, "--recipe",
                                                    help=_recipe_help("omni3d_paper; not with a checkpoint, which "
                                                                      "carries its own sizes"))) -> None:
    """Print the network's parts with their parameter counts (default: the paper's model)."""
    from .stages.model_info import run_model_info

    run_model_info(list(args or []), recipe=recipe)


@app.command("eval", epilog=EPILOG)
def eval_(prepared: Path = typer.Option(..., "--prepared",
                                        help="prepared/ folder with the ground truth (moca3d prepare)."),
          out: Path = typer.Option(..., "--out", help="Output eval folder (e.g. runs/eval/NAME)."),
          checkpoint: Optional[Path] = typer.Option(None, "--checkpoint",
                                                    help="MoCA3D weights to run (ours or the reference's; a "
                                                         "path or a Hub id ORG/NAME[:FILE])."),
          features: Optional[Path] = typer.Option(None, "--features",
                                                  help="features/ folder of the prepared artifact (with "
                                                       "--checkpoint)."),
          predictions: Optional[Path] = typer.Option(None, "--predictions",
                                                     help="JSON lines from any model: ann_id + corners_px + depths_m, "
                                                          "or ann_id + bbox3d_cam; or the Omni3D evaluator's "
                                                          "per-image list (.json or .pth)."),
          predictions_format: str = typer.Option("auto", "--format",
                                                 help="Predictions format: auto, jsonl or omni3d."),
          export: Optional[str] = typer.Option(None, "--export",
                                               help="Also write the predictions as omni3d (predictions_omni3d.json)."),
          split: Optional[str] = typer.Option(None, "--split", help="Split to score (default: the recipe's, test)."),
          device: Optional[str] = DEVICE_OPTION,
          recipe: str = typer.Option("omni3d_paper", "--recipe", help=_recipe_help("omni3d_paper")),
          overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
          overrides: Optional[List[str]] = typer.Argument(None, help=_overrides_help("eval")),
          threads: Optional[int] = THREADS_OPTION) -> None:
    """Score a checkpoint or a predictions file: PAG_uv, PAG_d, NHD, IoU3D per dataset and pooled."""
    _threads(threads)
    from .hub import resolve_checkpoint
    from .recipe_loader import load_sections
    from .stages.evaluate import EvalConfig, run_eval

    given = [f"eval.{k}={v}" for k, v in (("split", split), ("device", device)) if v is not None]
    cfg = load_sections(recipe, given + _architecture_overrides(list(overrides or []), "eval"),
                        {"eval": EvalConfig})["eval"]
    if checkpoint is not None:
        checkpoint = resolve_checkpoint(checkpoint)
    run_eval(cfg, prepared, out, checkpoint=checkpoint, features=features, predictions=predictions,
             format=predictions_format, export=export, overwrite=overwrite)



@app.command(epilog=EPILOG)
def compare(runs: List[Path] = typer.Argument(..., help="Eval run directories (moca3d eval --out)."),
            out: Optional[Path] = typer.Option(None, "--out", help="Write compare.md, .csv, .tex, report.html here."),
            baseline: bool = typer.Option(True, "--baseline/--no-baseline", help="Add the box-corner baseline row."),
            overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out.")) -> None:
    """Several eval runs in the paper's Table 1 / Table 2 layout, best and second best marked."""
    from .stages.compare import run_compare

    run_compare(runs, out, baseline=baseline, overwrite=overwrite)


@app.command(epilog=EPILOG)
def predict(args: List[str] = typer.Argument(..., metavar="IMAGES_OR_DIRS_OR_VIDEOS... [predict.KEY=VALUE ...]",
                                             help="Images (any format OpenCV reads), folders of images, videos; "
                                                  "then any predict.KEY=VALUE overrides."),
            box: Optional[List[str]] = typer.Option(None, "--box",
                                                    help="X1,Y1,X2,Y2 tight 2D box in pixels (repeatable)."),
            boxes: Optional[Path] = typer.Option(None, "--boxes",
                                                 help='JSON file: a list of boxes, each 4 numbers x1,y1,x2,y2 or an '
                                                      'object {"box": 4 numbers, "id": label}; or a folder of '
                                                      'such files, one per picture (<name>.json).'),
            detections: Optional[Path] = typer.Option(None, "--detections",
                                                      help="A 2D detector's COCO results JSON: [{image_id | file_name, "
                                                           "bbox x,y,w,h, score, category_id}] (+ an images table)."),
            min_score: Optional[float] = typer.Option(None, "--min-score", help="Keep detections scoring at least."),
            categories: Optional[str] = typer.Option(None, "--categories",
                                                     help="Comma-separated category_id values to keep."),
            K: Optional[str] = typer.Option(None, "--K",
                                            help="FX,FY,CX,CY intrinsics in pixels (default: MoCA3D's virtual camera, "
                                                 "flagged as assumed)."),
            checkpoint: str = typer.Option(..., "--checkpoint",
                                           help="MoCA3D weights (ours or the reference's moca3d.safetensors), or a "
                                                "Hugging Face Hub id ORG/NAME[:FILE]."),
            backbone: str = typer.Option(..., "--backbone",
                                         help="DINOv3 the model was trained with (.pth, Hugging Face folder, or Hub "
                                              "id such as facebook/dinov3-vitl16-pretrain-lvd1689m)."),
            out: Path = typer.Option(..., "--out",
                                     help="Output folder: predictions.json + overlay.png for one image with boxes, "
                                          "else predictions.jsonl (+ overlays/)."),
            overlays: bool = typer.Option(False, "--overlays",
                                          help="Many images: write overlays/<image>.png (a video: overlay.mp4)."),
            heatmaps: bool = typer.Option(False, "--heatmaps",
                                          help="Also write heatmaps.png (each corner's heatmap around its box)."),
            control: bool = typer.Option(False, "--control",
                                         help="Also write control/: per-object edge and depth maps for generation "
                                              "pipelines."),
            resume: bool = typer.Option(False, "--resume",
                                        help="Continue into --out, skipping images already in predictions.jsonl."),
            ignore_exif: bool = typer.Option(False, "--ignore-exif",
                                             help="Read pictures in stored orientation (default: as displayed)."),
            device: Optional[str] = DEVICE_OPTION,
            dtype: Optional[str] = typer.Option(None, "--dtype",
                                                help="Backbone compute dtype: auto | fp32 | bf16 | fp16 (as "
                                                     "cache-features; default: the recipe's, auto)."),
            batch_size: Optional[int] = typer.Option(None, "--batch-size", min=1,
                                                     help="Images per backbone pass (default: the recipe's)."),
            recipe: str = typer.Option("omni3d_paper", "--recipe", help=_recipe_help("omni3d_paper")),
            overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
            threads: Optional[int] = THREADS_OPTION) -> None:
    """Corners, depths and a 3D box for each 2D box: one image, folders, or a video with a detector's boxes."""
    import dataclasses

    _threads(threads)

    from .recipe_loader import load_sections
    from .stages.predict import run_predict
    from .stages.predict_setup import PredictConfig, parse_K, parse_numbers, read_boxes_file
    from .stages.prepare import PrepareConfig

    overrides = [a for a in args if "=" in a and not Path(a).exists()]
    inputs = [Path(a) for a in args if a not in overrides]
    given = [parse_numbers(b, 4, "--box") for b in box or []]
    ids = list(range(len(given)))
    boxes_dir = boxes if boxes is not None and boxes.is_dir() else None
    if boxes is not None and boxes_dir is None:
        more, more_ids = read_boxes_file(boxes)
        given += more
        ids += more_ids
    flags = {"device": device, "dtype": dtype, "batch_size": batch_size, "min_score": min_score,
             "categories": None if categories is None else f"[{categories}]"}
    settings = [f"predict.{k}={v}" for k, v in flags.items() if v is not None]
    settings += [f"predict.{k}=true" for k, v in (("overlays", overlays), ("heatmaps", heatmaps),
                                                  ("control", control), ("ignore_exif", ignore_exif)) if v]
    sections = load_sections(recipe, settings + _architecture_overrides(overrides, "predict"),
                             {"predict": PredictConfig, "prepare": PrepareConfig})
    cfg = sections["predict"]
    if cfg.min_box_area_px is None:  # the training filter's smallest box is the one definition of "too small"
        cfg = dataclasses.replace(cfg, min_box_area_px=sections["prepare"].min_area_px)
    run_predict(cfg, inputs, out, checkpoint=checkpoint, backbone=backbone, boxes=given or None, ids=ids,
                boxes_dir=boxes_dir, detections=detections, K=parse_K(K), resume=resume, overwrite=overwrite)


@app.command(epilog=EPILOG)
def viz(prepared: Path = typer.Argument(..., help="prepared/ folder (moca3d prepare)."),
        ann_id: int = typer.Option(..., "--ann-id", help="Annotation id (the Omni3D annotation 'id')."),
        out: Optional[Path] = typer.Option(None, "--out", help="PNG to write (default: viz_ann<ID>.png).")) -> None:
    """Draw a prepared sample: image, GT cuboid and canonical corner indices, box, and its 512 letterbox."""
    from .stages.viz import run_viz

    run_viz(prepared, ann_id, out or Path(f"viz_ann{ann_id}.png"))


@app.command(epilog=EPILOG)
def demo(out: Path = typer.Option(Path("demo_out"), "--out", help="Folder for every stage's artifact."),
         quick: bool = typer.Option(False, "--quick", help="A smaller run (under a minute) for CI."),
         recipe: str = typer.Option("demo", "--recipe", help=_recipe_help("demo")),
         threads: Optional[int] = THREADS_OPTION,
         overrides: Optional[List[str]] = typer.Argument(None, help=_overrides_help("demo") + "; demo.images=N, "
                                                         "demo.backbone_depth=N, demo.backbone_heads=N")) -> None:
    """The whole chain on synthetic data on a CPU: synth, prepare, cache-features, train, eval, predict.

    An earlier demo's artifacts in --out are replaced; a folder holding anything else is refused."""
    _threads(threads)
    from .stages.demo import run_demo

    run_demo(out, quick=quick, recipe_name=recipe, overrides=list(overrides or []))

def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    _flags["debug"] = "--debug" in args
    set_quiet("--quiet" in args or "-q" in args)
    args = [a for a in args if a not in ("--debug", "--quiet", "-q")]
    try:
        rc = app(args=args, prog_name="moca3d", standalone_mode=False)
    except MocaError as exc:
        if _flags["debug"]:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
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
