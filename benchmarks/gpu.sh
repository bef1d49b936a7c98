#!/usr/bin/env bash
# GPU figures for every stage, from nothing but a clone:
#   bash benchmarks/gpu.sh                       # CUDA: new venv (torch CUDA wheels from PyPI), ViT-L/16, paper model
#   bash benchmarks/gpu.sh --device cpu --tiny --python .venv/bin/python     # the dry run the test suite runs
#
# 1. install: a venv in WORK/venv with `pip install torch` (PyPI's Linux wheel is the CUDA build) and
#    `pip install -e .` — or, with --python PATH, that interpreter's environment as it is;
# 2. data: `moca3d synth` and `moca3d prepare --recipe demo` (box_fill projected);
# 3. cache-features: a random ViT-L/16 in the original DINOv3 .pth layout (read by the real loader), bf16, img/s;
# 4. train: the paper model (omni3d_paper recipe), AMP auto (bf16 on CUDA), batch 32, samples/s of the
#    last epoch, next to the loader alone (the same DataLoader, workers and batched augmentation, no
#    model) — the loader's share is the fraction of the step time the loader needs;
# 5. eval: the trained checkpoint on the test split, instances/s;
# and the peak GPU memory of each stage (torch.cuda.max_memory_allocated). It prints one table and
# exits non-zero if any stage failed. --tiny: a tiny backbone and the demo model on a handful of
# images (seconds, any device). Budget on one GPU: ≤ 6 minutes after the install.
set -euo pipefail

DEVICE=cuda
TINY=0
PYTHON=""
WORK=""
while [[ $# -gt 0 ]]; do
  case "$1" in
    --device) DEVICE="$2"; shift 2 ;;
    --tiny) TINY=1; shift ;;
    --python) PYTHON="$2"; shift 2 ;;
    --work) WORK="$2"; shift 2 ;;
    -h|--help) sed -n '2,17p' "$0"; exit 0 ;;
    *) echo "gpu.sh: unknown argument $1 (see --help)" >&2; exit 2 ;;
  esac
done

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
if [[ -z "$WORK" ]]; then
  WORK="$(mktemp -d "${TMPDIR:-/tmp}/moca3d_gpu.XXXXXX")"
  trap 'rm -rf "$WORK"' EXIT
fi
mkdir -p "$WORK"
START=$SECONDS

if [[ -z "$PYTHON" ]]; then
  echo "[install] venv in $WORK/venv: torch from PyPI, then pip install -e $REPO"
  python3 -m venv "$WORK/venv"
  PYTHON="$WORK/venv/bin/python"
  "$PYTHON" -m pip install -q --upgrade pip
  "$PYTHON" -m pip install -q torch
  "$PYTHON" -m pip install -q -e "$REPO"
fi
INSTALL_S=$((SECONDS - START))
export PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}"
moca3d() { "$PYTHON" -m moca3d_cli.cli "$@"; }
# Fail in seconds, not after the data, on a machine without the device asked for.
"$PYTHON" -c "import sys; from moca3d_cli.devices import resolve_device; from moca3d_cli.errors import MocaError
try:
    resolve_device('$DEVICE')
except MocaError as e:
    sys.exit(f'gpu.sh: {e}')"

if [[ $TINY == 1 ]]; then IMAGES=48; else IMAGES=800; fi
echo "[data] moca3d synth ($IMAGES images) + prepare --recipe demo"
moca3d synth "$WORK/synth" --images "$IMAGES" --seed 0 --quiet
moca3d prepare --omni3d "$WORK/synth/Omni3D" --images-root "$WORK/synth" --out "$WORK/prepared" --recipe demo \
  --quiet

echo "[stages] cache-features, train, eval on $DEVICE"
"$PYTHON" - "$WORK" "$DEVICE" "$TINY" "$INSTALL_S" "$REPO" <<'PY'
import dataclasses
import os
import sys
import time
import traceback
from pathlib import Path

import torch

work, device_name, tiny, install_s, repo = Path(sys.argv[1]), sys.argv[2], sys.argv[3] == "1", sys.argv[4], sys.argv[5]
sys.path.insert(0, str(Path(repo) / "benchmarks"))

from moca3d_cli.recipe_loader import load_sections  # noqa: E402
from moca3d_cli.console import set_quiet  # noqa: E402
from moca3d_cli.data.features import FeatureReader  # noqa: E402
from moca3d_cli.data.samples import read_samples  # noqa: E402
from moca3d_cli.devices import configure_threads, resolve_device  # noqa: E402
from moca3d_cli.model.backbone import resolve_dtype  # noqa: E402
from moca3d_cli.model.random_backbone import make_random_original_checkpoint  # noqa: E402
from moca3d_cli.config.data import FeaturesConfig  # noqa: E402
from moca3d_cli.config.eval import EvalConfig  # noqa: E402
from moca3d_cli.stages.cache_features import run_cache_features  # noqa: E402
from moca3d_cli.stages.eval.evaluate import run_eval  # noqa: E402
from moca3d_cli.stages.train import BEST_WEIGHTS, load_recipe, run_train  # noqa: E402
from train import loader, time_loader  # noqa: E402  (benchmarks/train.py: the loader alone)

device = resolve_device(device_name)
threads = configure_threads(None)
cuda = device.type == "cuda"
workers = 0 if tiny else min(8, len(os.sched_getaffinity(0)))
set_quiet(True)
rows, failed = [], []
prepared = work / "prepared"


def peak_gb():
    return f"{torch.cuda.max_memory_allocated(device) / 2**30:.2f}" if cuda else "-"


def stage(name, fn):
    """Run one stage; a failure is recorded (and later stages that need it fail too), not raised."""
    if cuda:
        torch.cuda.reset_peak_memory_stats(device)
    t0 = time.perf_counter()
    try:
        figure, note = fn()
    except Exception as exc:  # a benchmark reports every stage, then exits non-zero
        traceback.print_exc()
        failed.append(name)
        rows.append((name, "FAILED", f"{type(exc).__name__}: {exc}"[:90], "-", f"{time.perf_counter() - t0:.0f}"))
        return
    rows.append((name, figure, note, peak_gb(), f"{time.perf_counter() - t0:.0f}"))


if tiny:
    vit = dict(embed_dim=32, depth=1, num_heads=2)
    recipe_name, batch = "demo", 8
    # Tiny: the demo model on the tiny backbone's channels, two short epochs.
    train_overrides = ["model.feature_channels=32", "train.epochs=1", "train.epoch_length=32", "train.val_samples=8"]
else:
    vit = dict(embed_dim=1024, depth=24, num_heads=16)  # ViT-L/16
    recipe_name, batch = "omni3d_paper", 32
    train_overrides = ["train.epochs=2", "train.epoch_length=3200", "train.val_samples=256", "train.warmup_epochs=0"]
train_overrides += [f"train.batch_size={batch}", f"train.effective_batch_size={batch}", "train.amp=auto",
                    f"train.num_workers={workers}", f"train.device={device_name}"]
dtype = "bf16" if cuda else "fp32"  # bf16 on a CPU without native bf16 is ~100x slower than fp32


def cache():
    backbone = make_random_original_checkpoint(work / "vit.pth", seed=0, **vit)
    cfg = load_sections(recipe_name, None, {"features": FeaturesConfig})["features"]
    cfg = dataclasses.replace(cfg, batch_size=32 if cuda else 4, num_workers=workers, dtype=dtype, device=device_name)
    stats = run_cache_features(prepared, backbone, work / "features", cfg)
    return (f"{stats['img_per_s']:.1f} img/s",
            f"ViT {vit['embed_dim']}x{vit['depth']}, {dtype}, {stats['computed']} images")


def train():
    recipe = load_recipe(recipe_name, train_overrides)
    run_train(recipe, prepared, work / "features", work / "train")
    import csv

    with open(work / "train" / "results.csv") as f:
        last = list(csv.DictReader(f))[-1]
    rate = float(last["train_samples_per_s"])
    # The loader alone: the training DataLoader (HDF5 read, worker augmentation, collate) and the batched
    # augmentation on the device, without the model.
    samples = read_samples(prepared, "train")
    dl = loader(samples, FeatureReader(work / "features"), recipe, batch, workers, batch * 12)
    loader_rate, _ = time_loader(dl, 10, device)
    return (f"{rate:.1f} samples/s",
            f"{recipe_name}, batch {batch}, amp {recipe.train.amp}; loader alone {loader_rate:.0f} samples/s "
            f"= {100 * rate / loader_rate:.0f}% of the step time")


def evaluate():
    t0 = time.perf_counter()
    cfg = dataclasses.replace(load_sections("omni3d_paper", None, {"eval": EvalConfig})["eval"], split="test",
                              device=device_name, batch_size=64)
    metrics = run_eval(cfg, prepared, work / "eval",
                       checkpoint=work / "train" / BEST_WEIGHTS, features=work / "features")
    n = metrics["total"]["n"]
    return (f"{n / (time.perf_counter() - t0):.1f} inst/s",
            f"{n} test instances, PAG_uv {metrics['total']['pag_uv_px512']:.1f} px")


stage("cache-features", cache)
stage("train", train)
stage("eval", evaluate)

from rich.table import Table  # noqa: E402

from moca3d_cli.console import print_table  # noqa: E402

set_quiet(False)
gpu = torch.cuda.get_device_name(device) if cuda else f"CPU {torch.backends.cpu.get_cpu_capability()}"
native = resolve_dtype("auto", device) == torch.bfloat16
table = Table(title=f"moca3d on {gpu}, torch {torch.__version__}, {threads} threads, bf16 "
                    f"{'native' if native else 'not native'}; install {install_s} s")
for col in ("stage", "rate", "what", "peak GPU GiB", "s"):
    table.add_column(col, justify="left" if col in ("stage", "what") else "right")
for row in rows:
    table.add_row(*row)
print_table(table)
if failed:
    print(f"gpu.sh: failed: {', '.join(failed)}", file=sys.stderr)
    sys.exit(1)
PY
echo "[done] $((SECONDS - START)) s in all"
