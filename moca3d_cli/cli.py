"""The `moca3d` command line: thin Typer commands that parse, validate and call a stage.

`--quiet` and `--debug` are accepted anywhere on the command line. A user error (MocaError) ends
with one line on stderr and exit 1; `--debug` shows the traceback.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import List, Optional

import typer

from . import __version__
from .console import print_table, set_quiet
from .errors import MocaError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="MoCA3D: 3D box corners from one image and a 2D box. "
                       "Stages: synth, prepare, cache-features, train, eval, predict, demo; "
                       "status shows an artifact's chain.")

_flags = {"debug": False}

OVERRIDES_HELP = "key=value config overrides (e.g. train.lr=3e-4)"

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


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Print the version and exit.")) -> None:
    """MoCA3D command-line suite."""


@app.command()
def status(directory: Path = typer.Argument(...,
                                            help="An artifact directory (prepared, features, train, eval or "
                                                 "predict).")) -> None:
    """Print the chain of an artifact and whether each link is fresh."""
    from rich.table import Table

    from .artifacts import chain

    rows = chain(directory)
    table = Table(title=f"moca3d status {directory}")
    for col in ("artifact", "kind", "role", "id", "state"):
        table.add_column(col)
    for r in rows:
        table.add_row("  " * r["depth"] + r["path"], r["kind"], r["role"] or "", r["id"].removeprefix("sha256:")[:12],
                      r["state"])
    print_table(table)
    if any(r["state"].startswith(("stale", "missing", "broken")) for r in rows):
        raise typer.Exit(1)


@app.command()
def synth(out: Path = typer.Argument(..., help="Output folder: Omni3D/<Source>_<split>.json and the images."),
          images: int = typer.Option(1000, "--images", min=1, help="Number of images over all sources and splits."),
          seed: int = typer.Option(0, "--seed", help="Random seed; the same seed gives the same dataset."),
          overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing OUT."),
          threads: Optional[int] = THREADS_OPTION) -> None:
    """Write a synthetic dataset in the Omni3D layout (rendered cuboids, every annotation field filled)."""
    _threads(threads)
    from .data.synth import SynthConfig, write_synth

    write_synth(SynthConfig(images=images, seed=seed), out, overwrite=overwrite)


@app.command()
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
            recipe: str = typer.Option("omni3d_paper", "--recipe",
                                       help="Recipe name or YAML path (its prepare: section)."),
            device: Optional[str] = typer.Option(None, "--device",
                                                 help="Device for SAM2 (default: CUDA if available)."),
            overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
            overrides: Optional[List[str]] = typer.Argument(None, help=OVERRIDES_HELP),
            threads: Optional[int] = THREADS_OPTION) -> None:
    """Filter, project and order Omni3D annotations into prepared/ (annotations, samples.h5, report)."""
    _threads(threads)
    from .config import load_sections
    from .stages.prepare import PrepareConfig, run_prepare

    given = [f"prepare.box_fill={box_fill}"] if box_fill is not None else []
    if sam2 is not None:
        given.append(f"prepare.sam2_checkpoint={sam2}")
    if device is not None:
        given.append(f"prepare.device={device}")
    if splits:
        given.append(f"prepare.splits=[{','.join(splits)}]")
    cfg = load_sections(recipe, given + list(overrides or []), {"prepare": PrepareConfig})["prepare"]
    run_prepare(cfg, omni3d, images_root, out, overwrite=overwrite, source=f"recipe {recipe}")


@app.command()
def train(prepared: Path = typer.Option(..., "--prepared", help="prepared/ folder (moca3d prepare)."),
          features: Path = typer.Option(..., "--features",
                                        help="features/ folder of that prepared artifact (moca3d cache-features)."),
          out: Optional[Path] = typer.Option(None, "--out",
                                             help="Run folder (default: runs/train/<recipe>, numbered if taken)."),
          recipe: Optional[str] = typer.Option(None, "--recipe",
                                               help="Recipe name or YAML path (default omni3d_paper; with --resume, "
                                                    "the run's config.yaml)."),
          init: Optional[Path] = typer.Option(None, "--init",
                                              help="Start from these weights (any checkpoint load_model accepts)."),
          resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from its last checkpoint."),
          device: Optional[str] = typer.Option(None, "--device",
                                               help="cpu, cuda or cuda:N (default: CUDA if available)."),
          stop_after: Optional[int] = typer.Option(None, "--stop-after", min=1,
                                                   help="Stop after this many epochs of this invocation (continue "
                                                        "later with --resume)."),
          overrides: Optional[List[str]] = typer.Argument(None, help=OVERRIDES_HELP),
          threads: Optional[int] = THREADS_OPTION) -> None:
    """Train MoCA3D on cached features; under torchrun --nproc-per-node K it runs DDP."""
    _threads(threads)
    from .stages.train import default_out, load_recipe, resume_recipe, run_train

    given = ([f"train.device={device}"] if device is not None else []) + list(overrides or [])
    if resume:
        if out is None:
            raise MocaError("--resume: name the run to continue with --out DIR")
        cfg = load_recipe(recipe, given) if recipe is not None else resume_recipe(out, given)
    else:
        cfg = load_recipe(recipe or "omni3d_paper", given)
        out = out or default_out(recipe or "omni3d_paper")
    run_train(prepared, features, out, cfg, init=init, resume=resume, stop_after=stop_after)


@app.command("cache-features")
def cache_features(prepared: Optional[Path] = typer.Option(None, "--prepared",
                                                           help="prepared/ folder (moca3d prepare)."),
                   backbone: Optional[Path] = typer.Option(None, "--backbone",
                                                           help="DINOv3 checkpoint: the original .pth or a Hugging "
                                                                "Face folder."),
                   out: Path = typer.Option(..., "--out",
                                            help="Output features/ folder (with --merge: the folder of shards)."),
                   device: Optional[str] = typer.Option(None, "--device",
                                                        help="cpu, cuda or cuda:N (default: CUDA if available)."),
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
                   recipe: str = typer.Option("omni3d_paper", "--recipe",
                                              help="Recipe name or YAML path (its features: section)."),
                   overrides: Optional[List[str]] = typer.Argument(None, help=OVERRIDES_HELP),
                   threads: Optional[int] = THREADS_OPTION) -> None:
    """Cache frozen DINOv3 features of every image of a prepared artifact (HDF5, one row per image)."""
    _threads(threads)
    from .config import load_sections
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
    run_cache_features(prepared, backbone, out, cfg, shard=parse_shard(shard), resume=resume, dry_run=dry_run)


@app.command("model-info")
def model_info(args: Optional[List[str]] = typer.Argument(None, metavar="[CKPT] [model.KEY=VALUE ...]",
                                                          help="A checkpoint (ours or the reference's) and/or "
                                                               "model.KEY=VALUE overrides."),
               recipe: Optional[str] = typer.Option(None, "--recipe",
                                                    help="Recipe name or YAML path (its model: section).")) -> None:
    """Print the network's parts with their parameter counts (default: the paper's model)."""
    from .model.summary import model_info as run_model_info

    given = list(args or [])
    overrides = [a for a in given if "=" in a and not Path(a).exists()]
    checkpoints = [a for a in given if a not in overrides]
    if len(checkpoints) > 1:
        raise MocaError(f"model-info: one checkpoint at a time, got {', '.join(checkpoints)}")
    run_model_info(checkpoints[0] if checkpoints else None, recipe, overrides)


@app.command("eval")
def eval_(prepared: Path = typer.Option(..., "--prepared",
                                        help="prepared/ folder with the ground truth (moca3d prepare)."),
          out: Path = typer.Option(..., "--out", help="Output eval folder (e.g. runs/eval/NAME)."),
          checkpoint: Optional[Path] = typer.Option(None, "--checkpoint",
                                                    help="MoCA3D weights to run (ours or the reference's)."),
          features: Optional[Path] = typer.Option(None, "--features",
                                                  help="features/ folder of the prepared artifact (with "
                                                       "--checkpoint)."),
          predictions: Optional[Path] = typer.Option(None, "--predictions",
                                                     help="JSON lines from any model: ann_id + corners_px + depths_m, "
                                                          "or ann_id + bbox3d_cam."),
          split: Optional[str] = typer.Option(None, "--split", help="Split to score (default: the recipe's, test)."),
          device: Optional[str] = typer.Option(None, "--device",
                                               help="cpu, cuda or cuda:N (default: CUDA if available)."),
          recipe: Optional[str] = typer.Option(None, "--recipe", help="Recipe name or YAML path (its eval: section)."),
          overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
          overrides: Optional[List[str]] = typer.Argument(None, help=OVERRIDES_HELP),
          threads: Optional[int] = THREADS_OPTION) -> None:
    """Score a checkpoint or a predictions file: PAG_uv, PAG_d, NHD, IoU3D per dataset and pooled."""
    _threads(threads)
    from .config import load_sections
    from .stages.evaluate import EvalConfig, run_eval

    given = [f"eval.{k}={v}" for k, v in (("split", split), ("device", device)) if v is not None]
    cfg = load_sections(recipe, given + list(overrides or []), {"eval": EvalConfig})["eval"]
    run_eval(cfg, prepared, out, checkpoint=checkpoint, features=features, predictions=predictions, overwrite=overwrite)



@app.command()
def predict(image: Path = typer.Argument(..., help="An RGB image (any format OpenCV reads)."),
            box: Optional[List[str]] = typer.Option(None, "--box",
                                                    help="X1,Y1,X2,Y2 tight 2D box in pixels (repeatable)."),
            boxes: Optional[Path] = typer.Option(None, "--boxes",
                                                 help='JSON file: a list of boxes, each 4 numbers x1,y1,x2,y2 or an '
                                                      'object {"box": 4 numbers, "id": label}.'),
            K: Optional[str] = typer.Option(None, "--K",
                                            help="FX,FY,CX,CY intrinsics in pixels (default: MoCA3D's virtual camera, "
                                                 "flagged as assumed)."),
            checkpoint: Path = typer.Option(..., "--checkpoint",
                                            help="MoCA3D weights (ours or the reference's moca3d.safetensors)."),
            backbone: Path = typer.Option(..., "--backbone",
                                          help="DINOv3 checkpoint the model was trained with (.pth or Hugging Face "
                                               "folder)."),
            out: Path = typer.Option(..., "--out",
                                     help="Output folder: predictions.json, overlay.png (+ heatmaps.png, control/)."),
            heatmaps: bool = typer.Option(False, "--heatmaps",
                                          help="Also write heatmaps.png (each corner's heatmap around its box)."),
            control: bool = typer.Option(False, "--control",
                                         help="Also write control/: per-object edge and depth maps for generation "
                                              "pipelines."),
            device: Optional[str] = typer.Option(None, "--device",
                                                 help="cpu, cuda or cuda:N (default: CUDA if available)."),
            dtype: str = typer.Option("auto", "--dtype",
                                      help="Backbone compute dtype: auto | fp32 | bf16 | fp16 (as cache-features)."),
            overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing --out."),
            threads: Optional[int] = THREADS_OPTION) -> None:
    """Corners, depths and a 3D box for each 2D box of one image, with an overlay picture."""
    _threads(threads)
    from .stages.predict import PredictConfig, parse_K, parse_numbers, read_boxes_file, run_predict

    given = [parse_numbers(b, 4, "--box") for b in box or []]
    ids = list(range(len(given)))
    if boxes is not None:
        more, more_ids = read_boxes_file(boxes)
        given += more
        ids += more_ids
    cfg = PredictConfig(device=device, dtype=dtype, heatmaps=heatmaps, control=control, ids=ids)
    run_predict(image, given, checkpoint, backbone, out, parse_K(K), cfg, overwrite=overwrite)


@app.command()
def viz(prepared: Path = typer.Argument(..., help="prepared/ folder (moca3d prepare)."),
        ann_id: int = typer.Option(..., "--ann-id", help="Annotation id (the Omni3D annotation 'id')."),
        out: Optional[Path] = typer.Option(None, "--out", help="PNG to write (default: viz_ann<ID>.png).")) -> None:
    """Draw a prepared sample: image, GT cuboid and canonical corner indices, box, and its 512 letterbox."""
    from .stages.viz import run_viz

    run_viz(prepared, ann_id, out or Path(f"viz_ann{ann_id}.png"))


@app.command()
def demo(out: Path = typer.Option(Path("demo_out"), "--out", help="Folder for every stage's artifact."),
         quick: bool = typer.Option(False, "--quick", help="A smaller run (under a minute) for CI."),
         threads: Optional[int] = THREADS_OPTION,
         overrides: Optional[List[str]] = typer.Argument(None, help=OVERRIDES_HELP + "; demo.images=N, "
                                                         "demo.backbone_depth=N")) -> None:
    """The whole chain on synthetic data on a CPU: synth, prepare, cache-features, train, eval, predict.

    An earlier demo's artifacts in --out are replaced; a folder holding anything else is refused."""
    _threads(threads)
    from .stages.demo import run_demo

    run_demo(out, quick=quick, overrides=list(overrides or []))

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
