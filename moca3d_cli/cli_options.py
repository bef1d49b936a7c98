"""Every option and argument of the `moca3d` commands, declared once: its flag, default and help text.

cli.py's commands take these as their parameters' defaults (Typer's idiom); an option several commands
share (--recipe, --overwrite, --device, ...) is one object here.
"""

from __future__ import annotations

from pathlib import Path

import typer

from . import __version__
from .commands import COMMANDS

EPILOG = "Global options (anywhere on the line): --quiet / -q silences progress bars, logs and tables; --debug " \
         "shows the traceback of an error."


def opt(default, flag: str, text: str, **kw):
    return typer.Option(default, *flag.split(), help=text, **kw)


def overrides(command: str, extra: str = ""):
    reads = COMMANDS[command].reads
    return typer.Argument(None, help=f"section.KEY=VALUE overrides of what the recipe gives: {', '.join(reads)} "
                                     f"(e.g. {reads[0]}.KEY=VALUE){extra}")


def recipe(default: str | None = "omni3d_paper", shown: str = "omni3d_paper"):
    return opt(default, "--recipe", f"Recipe: a name in pipelines/ or a YAML path (default {shown}; `moca3d config "
                                    "NAME` prints it).")


def omni3d(default):
    return opt(default, "--omni3d", "Omni3D JSON files or folders of <Source>_<split>.json (repeatable).")


def images_root(default):
    return opt(default, "--images-root", "Folder that the images' file_path is relative to.")


RECIPE = recipe()
DEVICE = opt(None, "--device", "cpu, cuda or cuda:N (default: CUDA if available; under torchrun the local rank's GPU).")
OVERWRITE = opt(False, "--overwrite", "Replace an existing --out.")
THREADS = opt(None, "--threads", "CPU threads for torch (default: OMP_NUM_THREADS if set, else this process's cores "
                                 "not busy with other processes, shared among torchrun's local processes).", min=1)
SHARD = opt(None, "--shard", "I/N: slice I of N of the images (default under torchrun: RANK/WORLD_SIZE).")
DRY_RUN = opt(False, "--dry-run", "Estimate the time (and bytes) on a few images and print it; write nothing.")
PREPARED = opt(..., "--prepared", "prepared/ folder (moca3d prepare).")
SPLITS = opt(None, "--splits", "Splits to read (repeatable; default: prepare: the recipe's, boxfill: all).")
SAM2 = opt(None, "--sam2", "SAM2 checkpoint (.pt or Hugging Face folder; prepare: for --box-fill sam2).")
BATCH_SIZE = opt(None, "--batch-size", "Images per backbone pass (default: the recipe's; null there: 1 on CPU, 16 on "
                                       "CUDA).", min=1)
PREDICT_BATCH_SIZE = opt(None, "--batch-size", "Images per backbone pass (default: the recipe's predict.batch_size).",
                         min=1)
DTYPE = opt(None, "--dtype", "Backbone compute dtype: auto | bf16 | fp16 | fp32 (default: the recipe's, auto: bf16 "
                             "where native).")

# version and the global flags


def _version(value: bool) -> None:
    if value:
        typer.echo(f"moca3d {__version__}")
        raise typer.Exit()


VERSION = opt(False, "--version", "Print the version and exit.", is_eager=True, callback=_version)
QUIET = opt(False, "--quiet -q", "No progress bars, logs or tables (errors still print).")
DEBUG = opt(False, "--debug", "Show the traceback of an error.")
# config, status, synth, viz, compare
CONFIG_RECIPE = typer.Argument("omni3d_paper", help="Recipe: a name in pipelines/ or a YAML path.")
CONFIG_OVERRIDES = typer.Argument(None, help="section.KEY=VALUE overrides of any section.")
STATUS_DIR = typer.Argument(..., help="An artifact directory (prepared, features, train, eval or predict).")
SYNTH_OUT = typer.Argument(..., help="Output folder: Omni3D/<Source>_<split>.json and the images.")
SYNTH_IMAGES = opt(1000, "--images", "Number of images over all sources and splits.", min=1)
SYNTH_SEED = opt(0, "--seed", "Random seed; the same seed gives the same dataset.")
VIZ_PREPARED = typer.Argument(..., help="prepared/ folder (moca3d prepare).")
VIZ_ANN = opt(..., "--ann-id", "Annotation id (the Omni3D annotation 'id').")
VIZ_OUT = opt(None, "--out", "PNG to write, or a folder for viz_ann<ID>.png (default: viz_ann<ID>.png).")
COMPARE_RUNS = typer.Argument(..., help="Eval run directories (moca3d eval --out), and compare.KEY=VALUE "
                                        "overrides (compare.nhd=sum: the paper's NHD sum form).")
COMPARE_OUT = opt(None, "--out", "Write compare.md, .csv, .tex, report.html here.")
COMPARE_BASELINE = opt(True, "--baseline/--no-baseline", "Add the box-corner baseline row.")
COMPARE_LABEL = opt(None, "--label", "Row name of each run, in order (repeat once per run).")
# prepare, boxfill
PREPARE_OUT = opt(..., "--out", "Output prepared/ folder.")
BOX_FILL = opt(None, "--box-fill", "Missing bbox2D_tight: none | projected | sam2 (default: the recipe's).")
PREPARE_BOXES = opt(None, "--boxes", "boxes/ folder from moca3d boxfill for the same annotation files (implies "
                                     "--box-fill sam2).")
BOXFILL_OUT = opt(..., "--out", "Output boxes/ folder (with --merge: the folder of shards).")
SAM2_CONFIG = opt(None, "--sam2-config", "Config YAML of an original checkpoint, read as plain YAML (default: "
                                         "<stem>.yaml beside it, if any).")
TINY_QUICK = opt(False, "--quick", "A tiny run (seconds) for CI.")
DEMO_SEED = opt(0, "--seed", "Seed of the synthetic scenes and of training, 0..999 (1000 on are the shipped "
                                "backbone's and demo model's scenes).")
DEMO_MODEL_OUT = opt(Path("demo_model"), "--out", "Folder for the run and the model (demo_model.safetensors, "
                                                  "report.json).")
BOXFILL_RESUME = opt(False, "--resume", "Continue a killed run after its last finished image.")
BOXFILL_MERGE = opt(False, "--merge", "Join the complete shards in --out into boxes.h5.")
# cache-features
FEATURES_PREPARED = opt(None, "--prepared", "prepared/ folder (moca3d prepare).")
FEATURES_BACKBONE = opt(None, "--backbone", "DINOv3 checkpoint: the original .pth, a Hugging Face folder, or a Hub "
                                            "id ORG/NAME.")
FEATURES_OUT = opt(..., "--out", "Output features/ folder (with --merge: the folder of shards).")
FEATURES_RESUME = opt(False, "--resume", "Continue a killed or failed run without recomputing finished images.")
SKIP_BAD = opt(False, "--skip-bad-images", "Skip unreadable images (counted in the manifest) instead of failing.")
FEATURES_MERGE = opt(False, "--merge", "Join the complete shards in --out into features.h5.")
# train
TRAIN_FEATURES = opt(..., "--features", "features/ folder of that prepared artifact (moca3d cache-features).")
TRAIN_OUT = opt(None, "--out", "Run folder (default: runs/train/<recipe>, numbered if taken).")
TRAIN_RECIPE = recipe(None, "omni3d_paper; with --resume, the run's config.yaml")
TRAIN_INIT = opt(None, "--init", "Start from these weights (any checkpoint load_model accepts, or a Hub id "
                                 "ORG/NAME[:FILE]).")
TRAIN_RESUME = opt(False, "--resume", "Continue the run in --out from its last checkpoint.")
STOP_AFTER = opt(None, "--stop-after", "Stop after this many epochs of this invocation (continue later with "
                                       "--resume).", min=1)
# model-info
INFO_ARGS = typer.Argument(None, metavar="[CKPT] [model.KEY=VALUE ...]",
                           help="A checkpoint (ours or the reference's) and/or model.KEY=VALUE overrides.")
INFO_RECIPE = recipe(None, "omni3d_paper; not with a checkpoint, which carries its own sizes")
# eval
EVAL_PREPARED = opt(..., "--prepared", "prepared/ folder with the ground truth (moca3d prepare).")
EVAL_OUT = opt(..., "--out", "Output eval folder (e.g. runs/eval/NAME).")
EVAL_CHECKPOINT = opt(None, "--checkpoint", "MoCA3D weights to run (ours or the reference's; a path or a Hub id "
                                            "ORG/NAME[:FILE]).")
EVAL_FEATURES = opt(None, "--features", "features/ folder of the prepared artifact (with --checkpoint).")
EVAL_PREDICTIONS = opt(None, "--predictions", "JSON lines from any model: ann_id + corners_px + depths_m, or ann_id "
                                              "+ bbox3d_cam; or the Omni3D evaluator's per-image list (.json or "
                                              ".pth). Repeat it, or give a folder (Cube R-CNN's inference/ITER/), "
                                              "to merge one file per test set.")
EVAL_FORMAT = opt("auto", "--format", "Predictions format: auto, jsonl, omni3d or predict (predict's "
                                     "predictions.jsonl).")
EVAL_EXPORT = opt(None, "--export", "Also write the predictions as omni3d (predictions_omni3d.json + "
                                    "category_meta.json, as Cube R-CNN writes them).")
EVAL_AP = opt(False, "--ap", "Omni3D-format predictions: also Omni3D's AP2D/AP3D (ap.json, in percent).")
EVAL_SPLIT = opt(None, "--split", "Split to score (default: the recipe's, test).")
# predict
PREDICT_ARGS = typer.Argument(..., metavar="IMAGES_OR_DIRS_OR_VIDEOS... [predict.KEY=VALUE ...]",
                              help="Images (any format OpenCV reads), folders of images, videos; then any "
                                   "predict.KEY=VALUE overrides (a file named like one: ./NAME).")
BOX = opt(None, "--box", "X1,Y1,X2,Y2 tight 2D box in pixels (repeatable).")
PREDICT_BOXES = opt(None, "--boxes", 'JSON file: a list of boxes, each 4 numbers x1,y1,x2,y2 or an object {"box": 4 '
                                     'numbers, "id": label}; or a folder of such files, one per picture '
                                     '(<name>.json).')
DETECTIONS = opt(None, "--detections", "A 2D detector's COCO results JSON: [{image_id | file_name, bbox x,y,w,h, "
                                       "score, category_id}] (+ an images table).")
MIN_SCORE = opt(None, "--min-score", "Keep detections scoring at least.")
CATEGORIES = opt(None, "--categories", "Comma-separated category_id values to keep.")
K = opt(None, "--K", "FX,FY,CX,CY intrinsics in pixels (default: MoCA3D's virtual camera, flagged as assumed).")
PREDICT_CHECKPOINT = opt(..., "--checkpoint", "MoCA3D weights (ours or the reference's moca3d.safetensors), or a "
                                              "Hugging Face Hub id ORG/NAME[:FILE].")
PREDICT_BACKBONE = opt(..., "--backbone", "DINOv3 the model was trained with (.pth, Hugging Face folder, or Hub id "
                                          "such as facebook/dinov3-vitl16-pretrain-lvd1689m).")
PREDICT_OUT = opt(..., "--out", "Output folder: predictions.json + overlay.png for one image with boxes, else "
                                "predictions.jsonl (+ overlays/).")
OVERLAYS = opt(False, "--overlays", "Many images: write overlays/<image>.png (a video: overlay.mp4).")
HEATMAPS = opt(False, "--heatmaps", "Also write heatmaps.png (each corner's heatmap around its box).")
CONTROL = opt(False, "--control", "Also write control/: per-object edge and depth maps for generation pipelines.")
PREDICT_RESUME = opt(False, "--resume", "Continue into --out, skipping images already in predictions.jsonl.")
IGNORE_EXIF = opt(False, "--ignore-exif", "Read pictures in stored orientation (default: as displayed).")
# demo
DEMO_OUT = opt(Path("demo_out"), "--out", "Folder for every stage's artifact.")
DEMO_QUICK = opt(False, "--quick", "A smaller run (under a minute) for CI.")
DEMO_RECIPE = recipe("demo", "demo")
# serve
HOST = opt(None, "--host", "Address to listen on (default: the recipe's, 127.0.0.1); another needs --token or "
                           "--no-auth.")
PORT = opt(None, "--port", "TCP port (default: the recipe's, 8000).")
TOKEN = opt(None, "--token", "Bearer token clients must send to /v1/ (or MOCA3D_SERVE_TOKEN).",
            envvar="MOCA3D_SERVE_TOKEN")
NO_AUTH = opt(False, "--no-auth", "Serve a non-loopback --host without a token.")
ALLOWED_HOST = opt(None, "--allowed-host", "A Host name clients reach the server by, besides loopback names and "
                                           "--host (repeat it; '*' for any).")
WORKERS = opt(None, "--workers", "Processes, one model copy each (default: the recipe's, 1).", min=1)
