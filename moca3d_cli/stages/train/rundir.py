"""The run folder `runs/train/NAME/`: whether a run may start or resume in it, and everything written to it.

Every epoch appends a row to `results.csv`, redraws `plots/`, logs to `tensorboard/` (when the package
is installed), writes `checkpoints/last.safetensors` and then `checkpoints/last.state.pt` — the state
file is the commit point, read back with `torch.load(weights_only=True)` so a crafted one cannot run
code. `manifest.json` comes last, when the schedule is complete.

A folder holding only what a run writes before its first state file (a run killed in its first epoch)
is replaced by a new run, with or without `--resume`; anything else there is refused.
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
import shutil
from pathlib import Path

import torch

from ...artifacts import input_ref, write_manifest
from ...artifacts.writers import atomic_path, atomic_write, write_atomic, write_csv
from ...bounded import read_text
from ...console import log
from ...errors import MocaError
from ...model import save_checkpoint
from ...recipe_loader import dump_yaml, to_dict
from .train_recipe import CONFIG_FILE, TrainRecipe

RESULTS_FILE = "results.csv"
MANIFEST_FILE = "manifest.json"
LAST_WEIGHTS = "checkpoints/last.safetensors"
LAST_STATE = "checkpoints/last.state.pt"
BEST_WEIGHTS = "checkpoints/best.safetensors"
# What a run writes at the top of its folder (plus the writers' `.NAME.tmp-PID` siblings).
RUN_ENTRIES = frozenset({CONFIG_FILE, RESULTS_FILE, "checkpoints", "plots", "tensorboard"})
TEMP_NAME = re.compile(r"\..+\.tmp-\d+")
STATE_KEYS = ("epoch", "world_size", "model", "optimizer", "scheduler", "scaler", "ema", "sampler", "rng", "best")


# -- may a run start here? ------------------------------------------------------------------------------
def _is_dead_run(out: Path) -> bool:
    """A folder a run left before its first checkpoint: nothing but what a run writes, no manifest, no state."""
    names = {p.name for p in out.iterdir()}
    return not (out / LAST_STATE).exists() and all(n in RUN_ENTRIES or TEMP_NAME.fullmatch(n) for n in names)


def launcher_restart() -> int:
    """How many times torchrun (`--max-restarts N`) has restarted this job's workers after one was lost; 0 on
    the first attempt and outside torchrun."""
    try:
        return max(int(os.environ.get("TORCHELASTIC_RESTART_COUNT", "0")), 0)
    except ValueError:
        return 0


def check_out(out: Path, resume: bool, world_size: int, epochs: int, is_main: bool) -> tuple[dict | None, bool]:
    """(the state to resume from or None, whether the folder is to be replaced), refusing a folder that
    cannot be used before anything in it changes. A job torchrun restarted after losing a worker resumes
    by itself: the folder is its own first attempt's."""
    state_path = out / LAST_STATE
    restart = launcher_restart()
    if restart and not resume:
        resume = True
        if is_main:
            log(f"train: torchrun restart {restart} after a lost worker; resuming {out} from its last checkpoint")
    if resume and state_path.is_file():
        return load_state(state_path, world_size, epochs), False
    if not out.exists() or not any(out.iterdir()):
        if resume and is_main:
            log(f"train: {out} has no {LAST_STATE} (the run never finished an epoch); starting it over")
        return None, False
    if not _is_dead_run(out):
        if resume:
            raise MocaError(f"{out}: no {LAST_STATE} to resume from, and the folder holds more than a run killed "
                            f"in its first epoch leaves; choose another --out")
        raise MocaError(f"{out}: already exists; pass --resume to continue it or choose another --out")
    if is_main:
        why = f"{out} has no {LAST_STATE} and no {MANIFEST_FILE} (a run killed in its first epoch)"
        log(f"train: {why}; starting it over in its place")
    return None, True


def start_out(out: Path, recipe: TrainRecipe, replace: bool) -> None:
    """The folder (emptied first when it held a dead run), its resolved config.yaml, and no manifest
    until the schedule is complete."""
    if replace:
        for child in out.iterdir():
            if child.is_dir() and not child.is_symlink():
                shutil.rmtree(child)
            else:
                child.unlink()
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    remove_dead_temporaries(out / "checkpoints")
    (out / MANIFEST_FILE).unlink(missing_ok=True)   # incomplete again until the schedule ends
    write_atomic(out / CONFIG_FILE, dump_yaml(recipe))


# -- the resume state -----------------------------------------------------------------------------------
class _KeepsWriteErrors:
    """A file for torch.save that remembers the OSError its write raised: torch's zip writer turns it into a
    RuntimeError (`basic_ios::clear: iostream error`, `unexpected pos`) that no longer says "disk full"."""

    def __init__(self, f, name: Path):
        self.f, self.name, self.error = f, name, None

    def write(self, data) -> int:
        try:
            return self.f.write(data)
        except OSError as exc:
            self.error = OSError(exc.errno, exc.strerror, str(self.name))
            raise

    def flush(self) -> None:
        self.f.flush()


def save_state(state: dict, path: Path) -> None:
    """The resume state, atomically; a disk that fills meanwhile is the OSError naming `path` (one line from
    the CLI), and the temporary file is gone."""
    with atomic_write(path, "wb") as f:
        out = _KeepsWriteErrors(f, path)
        try:
            torch.save(state, out)
        except RuntimeError:
            if out.error is not None:
                raise out.error from None
            raise


def remove_dead_temporaries(folder: Path) -> None:
    """The `.NAME.tmp-PID` files of writers killed mid-write (SIGKILL leaves a 0-byte `.last.state.pt.tmp-PID`)."""
    for tmp in folder.glob(".*.tmp-*"):
        pid = tmp.name.rpartition(".tmp-")[2]
        if pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
            tmp.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def load_state(path: Path, world_size: int, epochs: int) -> dict:
    """The state a run saved, read without running any code it might carry, and checked for use."""
    try:
        # Tensors, numbers, strings and containers only: a pickled object that would run code is refused.
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a bad file; each gets this one line
        text = str(exc)
        refused = re.search(r"Unsupported global: GLOBAL (\S+)", text)
        # torch's own message is a page that suggests loading the file unrestricted; name only what it wanted.
        reason = (f"it asks to run {refused.group(1)}" if refused
                  else text.splitlines()[0] if text else type(exc).__name__)
        raise MocaError(f"{path}: not a train state this version can read ({reason}); nothing was run from it. "
                        f"Start the run again without --resume in another --out") from None
    if not isinstance(state, dict):
        raise MocaError(f"{path}: not a train state (a {type(state).__name__}, not a mapping)")
    missing = [k for k in STATE_KEYS if k not in state]
    if missing:
        raise MocaError(f"{path}: not a complete train state (missing '{missing[0]}'); it cannot be resumed")
    if state["world_size"] != world_size:
        raise MocaError(f"{path}: saved by {state['world_size']} processes, resumed with "
                        f"{world_size}; resume with the same --nproc-per-node")
    if state["epoch"] + 1 >= epochs:
        raise MocaError(f"{path.parent.parent}: all {epochs} epochs are done; raise train.epochs to train on")
    return state


# -- per epoch ------------------------------------------------------------------------------------------
def write_results(path: Path, rows: list[dict]) -> None:
    columns = list(dict.fromkeys(k for row in rows for k in row))
    write_csv(path, columns, ({k: (f"{v:.8g}" if isinstance(v, float) else v) for k, v in row.items()} for row in rows))


def read_results(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def resumed_results(out: Path, last_epoch: int) -> list[dict]:
    """The rows of epochs 0..`last_epoch` from a run's results.csv, checked before a resume builds on them:
    one per epoch, in order, every cell a number. A missing or damaged file is one line (the state file
    is written after it each epoch, so a healthy folder always has these rows)."""
    path = out / RESULTS_FILE
    where = f"{path}: cannot resume from {out / LAST_STATE} (epoch {last_epoch + 1})"
    try:
        rows = list(csv.DictReader(io.StringIO(read_text(path, RESULTS_FILE), newline=""), strict=True))
    except csv.Error as exc:
        raise MocaError(f"{where}: {RESULTS_FILE} is not CSV ({exc}); start the run again in another --out") from None
    except MocaError as exc:
        raise MocaError(f"{where}: {exc}; start the run again in another --out") from None
    kept = rows[:last_epoch + 1]
    for i, row in enumerate(kept):
        bad = [k for k, v in row.items() if k is None or v is None or (v != "" and not _is_number(v))]
        if row.get("epoch") != str(i) or bad:
            what = f"column '{bad[0]}' is not a number" if bad else f"epoch {row.get('epoch')!r} where {i} belongs"
            raise MocaError(f"{where}: row {i + 1} of {RESULTS_FILE}: {what}; start the run again in another --out")
    if len(kept) < last_epoch + 1:
        raise MocaError(f"{where}: {RESULTS_FILE} has {len(kept)} epoch rows, the state is after epoch "
                        f"{last_epoch + 1}; start the run again in another --out")
    return kept


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _figure(path: Path, name: str, epochs: list[int], panels: list[list[str]], series) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(panels), 1, figsize=(6, 2.6 * len(panels) + 0.6), squeeze=False)
    fig.subplots_adjust(left=0.13, right=0.97, bottom=0.08, top=0.97, hspace=0.35)
    for ax, keys in zip(axes[:, 0], panels, strict=True):
        for k in keys:
            ax.plot(epochs, series(k), marker="o", markersize=2, label=k)
        positive = all(v > 0 for k in keys for v in series(k))
        ax.set_yscale("log" if name == "loss" and positive else "linear")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("epoch")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)


def plot(out: Path, rows: list[dict]) -> None:
    def series(key):
        return [float(r[key]) if r.get(key) not in (None, "") else math.nan for r in rows]

    plots = out / "plots"
    plots.mkdir(exist_ok=True)
    epochs = [int(r["epoch"]) + 1 for r in rows]
    columns = list(rows[-1])
    # One panel per quantity (val: one per metric, EMA and online weights as two lines).
    metrics = list(dict.fromkeys(k.rsplit("_", 1)[0] for k in columns if k.startswith("val_")))
    figures = {"loss": [[k for k in columns if k.startswith("loss")]], "lr": [["lr"]],
               "val": [[k for k in columns if k.rsplit("_", 1)[0] == m] for m in metrics]}
    for name, panels in figures.items():
        if panels and panels[0]:
            _figure(plots / f"{name}.png", name, epochs, panels, series)


def tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional; results.csv and plots/ carry the same numbers
        return None
    return SummaryWriter(str(out / "tensorboard"))


def log_scalars(writer, row: dict) -> None:
    """One epoch's results row as TensorBoard scalars, stepped by epoch."""
    for k, v in row.items():
        if k != "epoch":
            writer.add_scalar(k, float(v), row["epoch"])
    writer.flush()


def save_epoch(out: Path, rows: list[dict], recipe: TrainRecipe, online, best, meta: dict, state: dict) -> None:
    """results.csv, plots, the online weights, the best weights when `best` = (model, which) is given,
    and the resume state last."""
    write_results(out / RESULTS_FILE, rows)
    plot(out, rows)
    save_checkpoint(out / LAST_WEIGHTS, online, recipe.model, {**meta, "weights": "online"})
    if best is not None:
        model, which = best
        save_checkpoint(out / BEST_WEIGHTS, model, recipe.model, {**meta, "weights": which})
    save_state(state, out / LAST_STATE)


def finish(out: Path, recipe: TrainRecipe, prepared: Path, features: Path, init: Path | None, rows: list[dict],
           best: dict) -> None:
    """The manifest that marks the run complete."""
    inputs = [input_ref("prepared", prepared, "prepared"), input_ref("features", features, "features")]
    if init is not None:
        inputs.append(input_ref("init", init))
    write_manifest(out, "train", to_dict(recipe), inputs,
                   stats={"epochs": len(rows), "best": best, "final": dict(rows[-1])})
