"""`moca3d train`: fit MoCA3D on cached features (prepared + features artifacts -> runs/train/NAME/).

The run directory is written in place and resumes: every epoch appends a row to `results.csv`,
redraws `plots/`, writes `checkpoints/last.safetensors` (weights, reference key names) and then
`checkpoints/last.state.pt` (everything else needed to continue: optimizer, scheduler, scaler, EMA,
RNG of every rank, sampler, epoch) — the state file is the commit point. `best.safetensors` holds
the better of EMA and online weights by validation PAG_uv. `manifest.json` comes last, when the
schedule is complete. Under `torchrun` every rank trains on its shard of each epoch; rank 0 writes.

`train.task: cube` fine-tunes MoCA3D-Cube instead (model/cube.py, cube_loss.py): the network of the
`--init` checkpoint (its architecture, the recipe's training behaviour) with the Cube adapter on top,
trained on the Cube loss only; checkpoints hold both (the adapter under `cube.`), and the best one is
picked by validation IoU3D of the parametric box.
"""

from __future__ import annotations

import csv
import dataclasses
import math
import os
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from ..artifacts import check_made_from, input_ref, write_manifest
from ..config import dump_yaml, load_sections, recipe_path, to_dict
from ..console import log, progress_bar
from ..cube_loss import CubeLoss, CubeLossConfig
from ..data.augment import AugConfig, FeatureAugment, apply_batch
from ..data.dataset import EpochSampler, FeatureSamples, validation_rows
from ..data.features import FeatureReader
from ..data.samples import read_samples
from ..errors import MocaError
from ..geometry import LETTERBOX_SIZE
from ..losses import LossConfig, MoCA3DLoss
from ..metrics import instance_metrics, project_letterboxed
from ..model import (
    CubeConfig,
    MoCA3DConfig,
    MoCA3DCube,
    build_model,
    has_cube_head,
    load_cube_model,
    load_model,
    save_checkpoint,
    unwrap,
)
from ..model.checkpoint import check_state_dict
from ..model.cube import fine_tune_config
from ..training import (
    Dist,
    ModelEma,
    build_scheduler,
    init_distributed,
    param_groups,
    resolve_amp,
    rng_state,
    seed_everything,
    set_rng_state,
    shutdown_distributed,
)

CONFIG_FILE = "config.yaml"
RESULTS_FILE = "results.csv"
LAST_WEIGHTS = "checkpoints/last.safetensors"
LAST_STATE = "checkpoints/last.state.pt"
BEST_WEIGHTS = "checkpoints/best.safetensors"


@dataclass
class TrainConfig:
    seed: int = 42
    epochs: int = 120
    epoch_length: int = 50000           # annotations drawn per epoch (rounded up to whole optimizer steps)
    warmup_epochs: float = 5.0
    batch_size: int = 32                # per process and micro-batch
    effective_batch_size: int = 192     # batch_size × accumulation × world size; accumulation follows
    lr: float = 2e-4
    weight_decay: float = 0.02
    # First key that is a substring of a parameter name sets its LR multiplier.
    lr_multipliers: dict[str, float] = field(default_factory=lambda: {"transformer_decoder": 1.5, "box_embedding": 2.0})
    # Besides 1-D tensors and biases, names containing these are not decayed (the reference's list).
    no_decay: list[str] = field(default_factory=lambda: ["position_encoding", "box_embedding"])
    clip_grad_norm: float = 20.0
    ema_decay: float = 0.999            # 0 disables the EMA
    amp: Literal["auto", "off", "bf16", "fp16"] = "auto"
    device: str = "auto"
    num_workers: int = 2
    datasets: list[str] = field(default_factory=list)   # sources to use; empty = all
    train_split: str = "train"
    val_split: str = "val"
    val_samples: int = 5000
    val_batch_size: int = 64
    # moca3d: the network on its own losses; cube: MoCA3D-Cube fine-tuned from --init on the Cube loss.
    task: Literal["moca3d", "cube"] = "moca3d"


@dataclass
class TrainRecipe:
    """The sections `moca3d train` reads; saved whole as the run's `config.yaml`."""

    model: MoCA3DConfig = field(default_factory=MoCA3DConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    aug: AugConfig = field(default_factory=AugConfig)
    cube: CubeConfig = field(default_factory=CubeConfig)
    cube_loss: CubeLossConfig = field(default_factory=CubeLossConfig)


SECTIONS = {"model": MoCA3DConfig, "loss": LossConfig, "train": TrainConfig, "aug": AugConfig,
            "cube": CubeConfig, "cube_loss": CubeLossConfig}


def load_recipe(recipe: str | Path | None, overrides: list[str] | None = None) -> TrainRecipe:
    sections = load_sections(recipe_path(recipe) if recipe is not None else None, overrides, SECTIONS)
    out = TrainRecipe(**sections)
    out.model.validate(str(recipe or "model"))
    if out.train.task == "cube":
        out.cube.validate(f"{recipe or 'recipe'} cube")
        aug = out.aug
        if aug.enabled and (aug.rotation_deg > 0 or aug.flip_prob > 0):
            # A turned or mirrored feature map has no matching camera-frame box to supervise the cube with.
            raise MocaError(f"{recipe or 'recipe'}: train.task cube needs aug.rotation_deg 0 and aug.flip_prob 0 "
                            f"(got {aug.rotation_deg:g}, {aug.flip_prob:g}); feature noise and box jitter may stay")
    return out


def cube_recipe(recipe: TrainRecipe, init: Path | None) -> TrainRecipe:
    """A cube recipe with the `model:` section of the checkpoint it fine-tunes (its architecture and
    inference settings; the recipe's dropout and masking)."""
    if init is None:
        raise MocaError("train.task cube fine-tunes a MoCA3D checkpoint: pass --init CKPT (a `moca3d train` "
                        "checkpoint or the released moca3d.safetensors)")
    arch = load_model(init).config
    return dataclasses.replace(recipe, model=fine_tune_config(arch, recipe.model))


def resume_recipe(out: Path, overrides: list[str] | None = None) -> TrainRecipe:
    """The run's saved `config.yaml`, with overrides on top (e.g. more epochs, other workers)."""
    path = Path(out) / CONFIG_FILE
    if not path.is_file():
        raise MocaError(f"{out}: no {CONFIG_FILE}; nothing to resume (start it without --resume)")
    return load_recipe(path, overrides)


def default_out(recipe: str | Path, root: Path = Path("runs/train")) -> Path:
    """runs/train/<recipe stem>, then <stem>2, <stem>3, ... if taken."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise MocaError("--out: name the run folder under torchrun (every rank must write to the same one)")
    stem = Path(str(recipe)).name.removesuffix(".yaml")
    out, n = root / stem, 1
    while out.exists():
        n += 1
        out = root / f"{stem}{n}"
    return out


@dataclass
class _Plan:
    accum: int
    steps_per_epoch: int        # optimizer steps
    samples_per_epoch: int      # over all ranks


def _plan(cfg: TrainConfig, world: int) -> _Plan:
    per_step = cfg.batch_size * world
    if cfg.batch_size < 1 or cfg.effective_batch_size % per_step:
        raise MocaError(f"train.effective_batch_size {cfg.effective_batch_size} is not a multiple of "
                        f"train.batch_size × world size = {cfg.batch_size} × {world}; change one of them")
    accum = cfg.effective_batch_size // per_step
    steps = max(1, math.ceil(cfg.epoch_length / cfg.effective_batch_size))
    return _Plan(accum, steps, steps * cfg.effective_batch_size)



def _subset(samples, cfg: TrainConfig, split: str, source: str):
    keep = samples.split == split
    if cfg.datasets:
        present = sorted(set(samples.dataset.tolist()))
        missing = [d for d in cfg.datasets if d not in present]
        if missing:
            raise MocaError(f"{source}: train.datasets names '{missing[0]}', which is not in the data "
                            f"(sources present: {', '.join(present)})")
        keep &= np.isin(samples.dataset, cfg.datasets)
    if not keep.any():
        present = sorted(set(samples.split.tolist()))
        raise MocaError(f"{source}: no samples in split '{split}' (splits present: {', '.join(present)}); "
                        f"set train.{'train' if split == cfg.train_split else 'val'}_split")
    return samples.select(keep)


def _loader(dataset, batch_size: int, sampler, num_workers: int, seed: int, device: torch.device,
            drop_last: bool) -> DataLoader:
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers,
                      persistent_workers=num_workers > 0, pin_memory=device.type == "cuda", drop_last=drop_last,
                      generator=torch.Generator().manual_seed(seed))


def _to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _atomic_torch_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _write_results(path: Path, rows: list[dict]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    columns = list(dict.fromkeys(k for row in rows for k in row))
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        for row in rows:
            w.writerow({k: (f"{v:.8g}" if isinstance(v, float) else v) for k, v in row.items()})
    os.replace(tmp, path)


def read_results(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _plot(out: Path, rows: list[dict]) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
        if not panels or not panels[0]:
            continue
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
        tmp = plots / f".{name}.tmp.png"
        fig.savefig(tmp, dpi=100)
        plt.close(fig)
        os.replace(tmp, plots / f"{name}.png")


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional; results.csv and plots/ carry the same numbers
        return None
    return SummaryWriter(str(out / "tensorboard"))


VAL_METRICS = ("pag_uv_px512", "pag_d_pct", "nhd", "iou3d")
CUBE_VAL_METRICS = ("cube_nhd", "cube_iou3d")    # of MoCA3D-Cube's parametric box


def model_inputs(b: dict, cube: bool) -> tuple:
    """The network's positional inputs from a batch (MoCA3D-Cube also takes the camera)."""
    x = (b["features"], b["box_norm"], b["padding_mask"])
    return x + (b["K"], b["letterbox"], b["virtual_per_m"]) if cube else x


@torch.inference_mode()
def _validate(model, loader, device: torch.device, d: Dist) -> dict:
    """PAG_uv (Hungarian, 512 px), PAG_d (relative metric depth error, %), NHD and IoU3D, pooled
    over the instances of every rank; for MoCA3D-Cube also NHD and IoU3D of its box."""
    was_training = model.training
    model.eval()
    cube = isinstance(unwrap(model), MoCA3DCube)
    keys = VAL_METRICS + (CUBE_VAL_METRICS if cube else ())
    sums = torch.zeros(len(keys) + 1, dtype=torch.float64)
    for batch in loader:
        b = _to_device(batch, device)
        out = model(*model_inputs(b, cube))
        depth_m = out["depths_virtual"].float() / b["virtual_per_m"][:, None]
        gt = (batch["corners_norm"].numpy() * LETTERBOX_SIZE, batch["depth_m"].numpy(), batch["K"].numpy(),
              batch["letterbox"].numpy(), batch["bbox3d_cam"].numpy())
        m = instance_metrics(out["corners_px"].float().cpu().numpy(), depth_m.cpu().numpy(), *gt)
        if cube:
            box = out["cube_corners_m"].double().cpu().numpy()
            mc = instance_metrics(*project_letterboxed(box, gt[2], gt[3]), *gt, pred_box_cam=box)
            m = {**m, **{f"cube_{k}": mc[k] for k in ("nhd", "iou3d")}}
        sums += torch.tensor([float(m[k].sum()) for k in keys] + [len(batch["row"])], dtype=torch.float64)
    model.train(was_training)
    sums = d.all_reduce_sum(sums)
    n = max(float(sums[-1]), 1.0)
    return {k: float(sums[i]) / n for i, k in enumerate(keys)}


def run_train(prepared: Path, features: Path, out: Path, recipe: TrainRecipe, init: Path | None = None,
              resume: bool = False, stop_after: int | None = None) -> Path:
    """Train into `out`; returns `out`. `stop_after` ends this invocation after that many epochs,
    leaving a run that `resume=True` continues (for jobs with a time limit)."""
    d, device = init_distributed(recipe.train.device)
    trainer = None
    try:
        trainer = _Trainer(Path(prepared), Path(features), Path(out), recipe, d, device, init, resume)
        trainer.fit(stop_after)
    finally:
        # close the store here: a traceback or a figure can keep the trainer alive after we return,
        # and an open read handle blocks a later writer of the same file
        if trainer is not None:
            trainer.reader.close()
        shutdown_distributed(d)
    return Path(out)


class _Trainer:
    def __init__(self, prepared: Path, features: Path, out: Path, recipe: TrainRecipe, d: Dist,
                 device: torch.device, init: Path | None, resume: bool):
        self.prepared, self.features_dir, self.out, self.recipe, self.d, self.device = \
            prepared, features, out, recipe, d, device
        cfg = recipe.train
        self.init = init
        self.cube = cfg.task == "cube"
        if self.cube and not resume:
            recipe = self.recipe = cube_recipe(recipe, init)
        check_made_from(features, "features", prepared, "prepared")
        self._check_out(resume)
        self.plan = _plan(cfg, d.world_size)

        samples = read_samples(prepared)
        reader = self.reader = FeatureReader(features)
        if len(reader) != samples.num_images:
            raise MocaError(f"{features}: has {len(reader)} feature maps, {prepared} has {samples.num_images} images; "
                            f"rerun `moca3d cache-features --prepared {prepared}`")
        if reader.shape[1] != recipe.model.feature_channels:
            raise MocaError(f"{features}: features have {reader.shape[1]} channels, model.feature_channels is "
                            f"{recipe.model.feature_channels}; set model.feature_channels={reader.shape[1]}")
        if not reader.valid.all():
            # Images the backbone failed on have no features; their annotations cannot be used.
            bad = ~reader.valid[samples.image_index]
            if d.is_main:
                log(f"train: {int(bad.sum())} samples skipped: their images have no features in {features}")
            samples = samples.select(~bad)
        src = str(prepared / "samples.h5")
        self.train_samples = _subset(samples, cfg, cfg.train_split, src)
        val_samples = _subset(samples, cfg, cfg.val_split, src)
        val_samples = val_samples.select(validation_rows(val_samples.split, cfg.val_split, cfg.val_samples, cfg.seed))

        seed_everything(cfg.seed + d.rank)
        model = build_model(recipe.model)
        if self.cube:
            model = MoCA3DCube(model, recipe.cube)
        if init is not None:
            self._load_init(model, init)
        model.to(device)
        self.ema = ModelEma(model, cfg.ema_decay) if cfg.ema_decay > 0 else None
        self.model = model
        if d.enabled:
            model = torch.nn.parallel.DistributedDataParallel(
                model, device_ids=[device.index] if device.type == "cuda" else None)
        self.ddp_model = model
        groups = param_groups(self.model, cfg.lr, cfg.weight_decay, cfg.lr_multipliers, cfg.no_decay)
        self.optimizer = torch.optim.AdamW([{k: v for k, v in g.items() if k != "names"} for g in groups],
                                           lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.scheduler = build_scheduler(self.optimizer, self.plan.steps_per_epoch, cfg.warmup_epochs, cfg.epochs)
        self.amp = resolve_amp(cfg.amp, device)
        self.scaler = self.amp.scaler()
        self.criterion = CubeLoss(recipe.cube_loss) if self.cube else MoCA3DLoss(recipe.loss, recipe.model.input_size)

        self.sampler = EpochSampler(self.train_samples.dataset, self.train_samples.image_index,
                                    self.plan.samples_per_epoch, cfg.seed, d.rank, d.world_size)
        train_set = FeatureSamples(self.train_samples, reader, FeatureAugment(recipe.aug), cfg.seed)
        self.train_loader = _loader(train_set, cfg.batch_size, self.sampler, cfg.num_workers, cfg.seed + d.rank,
                                    device, drop_last=True)
        val_set = FeatureSamples(val_samples, reader)
        self.val_loader = _loader(val_set, cfg.val_batch_size, list(range(d.rank, len(val_samples), d.world_size)),
                                  cfg.num_workers, cfg.seed, device, drop_last=False)
        self.start_epoch, self.rows, self.best = 0, [], None
        if resume:
            self._load_state()
        self._start_out()

    # -- run directory ------------------------------------------------------------------------------
    def _check_out(self, resume: bool) -> None:
        """Refuse a run folder that cannot be used, before anything in it changes."""
        out, cfg = self.out, self.recipe.train
        self._resume_state = None
        if not resume:
            if out.exists() and any(out.iterdir()):
                raise MocaError(f"{out}: already exists; pass --resume to continue it or choose another --out")
            return
        path = out / LAST_STATE
        if not path.is_file():
            raise MocaError(f"{out}: no {LAST_STATE} to resume from; start the run without --resume")
        state = torch.load(path, map_location="cpu", weights_only=False)
        if state["world_size"] != self.d.world_size:
            raise MocaError(f"{path}: saved by {state['world_size']} processes, resumed with "
                            f"{self.d.world_size}; resume with the same --nproc-per-node")
        if state["epoch"] + 1 >= cfg.epochs:
            raise MocaError(f"{out}: all {cfg.epochs} epochs are done; raise train.epochs to train on")
        self._resume_state = state

    def _start_out(self) -> None:
        """The folder, its resolved config.yaml, and no manifest until the schedule is complete."""
        out = self.out
        if self.d.is_main:
            (out / "checkpoints").mkdir(parents=True, exist_ok=True)
            (out / "manifest.json").unlink(missing_ok=True)   # incomplete again until the schedule ends
            tmp = out / (CONFIG_FILE + ".tmp")
            tmp.write_text(dump_yaml(self.recipe))
            os.replace(tmp, out / CONFIG_FILE)
        self.d.barrier()

    def _load_init(self, model, init: Path) -> None:
        net = model.moca if self.cube else model
        state = load_model(init).state_dict()
        check_state_dict(net, state, f"--init {init} (against this recipe's model: section)")
        net.load_state_dict(state, strict=True)
        if self.cube and has_cube_head(init):   # continue from an adapter too
            cube_state = load_cube_model(init).cube.state_dict()
            check_state_dict(model.cube, cube_state,
                             f"--init {init} (its cube. keys against this recipe's cube: section)")
            model.cube.load_state_dict(cube_state, strict=True)

    def _with_targets(self, batch: dict) -> dict:
        """The Cube loss's ground truth for a training batch: geometric augmentation is off in cube
        runs (load_recipe), so each sample's camera and 3D box are its row's."""
        if not self.cube:
            return batch
        rows = batch["row"].numpy()
        s = self.train_samples
        return {**batch, "K": torch.from_numpy(s.K[rows]), "letterbox": torch.from_numpy(s.letterbox[rows]),
                "bbox3d_cam": torch.from_numpy(s.bbox3d_cam[rows])}

    def _load_state(self) -> None:
        state, self._resume_state = self._resume_state, None
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.scaler.load_state_dict(state["scaler"])
        if self.ema is not None:
            self.ema.load_state_dict(state["ema"])
        self.sampler.load_state_dict(state["sampler"])
        set_rng_state(state["rng"][self.d.rank])
        self.start_epoch, self.best = state["epoch"] + 1, state["best"]
        self.rows = [r for r in read_results(self.out / RESULTS_FILE) if int(r["epoch"]) <= state["epoch"]]

    # -- training -------------------------------------------------------------------------------------
    def fit(self, stop_after: int | None) -> None:
        cfg, d, plan = self.recipe.train, self.d, self.plan
        if d.is_main:
            log(f"train: {len(self.train_samples)} train samples, {len(self.val_loader.dataset)} val; "
                f"{plan.samples_per_epoch} samples/epoch = {plan.steps_per_epoch} steps × effective batch "
                f"{cfg.effective_batch_size} (= batch {cfg.batch_size} × accumulation {plan.accum} "
                f"× world {d.world_size}); "
                f"{self.amp.name} on {self.device}; sources {self.sampler.weights}")
        tb = _tensorboard(self.out) if d.is_main else None
        done = 0
        # The weights to keep: lowest PAG_uv; for MoCA3D-Cube highest IoU3D of its box (as the reference).
        key, sign = ("cube_iou3d", -1.0) if self.cube else ("pag_uv_px512", 1.0)
        for epoch in range(self.start_epoch, cfg.epochs):
            t0 = time.perf_counter()
            losses = self._train_epoch(epoch)
            train_seconds = time.perf_counter() - t0
            val = {"ema": _validate(self.ema.module, self.val_loader, self.device, d)} if self.ema else {}
            val["online"] = _validate(self.model, self.val_loader, self.device, d)
            pick = min(val, key=lambda k: sign * val[k][key])
            seconds = time.perf_counter() - t0
            row = {"epoch": epoch, "lr": self.optimizer.param_groups[0]["lr"], **losses}
            for which, m in val.items():
                row.update({f"val_{k}_{which}": v for k, v in m.items()})
            row["train_samples_per_s"] = plan.samples_per_epoch / train_seconds
            row["seconds"] = seconds
            self.rows.append(row)
            improved = self.best is None or sign * val[pick][key] < sign * self.best[f"val_{key}"]
            if improved:
                self.best = {"epoch": epoch, "weights": pick, **{f"val_{k}": v for k, v in val[pick].items()}}
            rng = self._gather_rng()
            if d.is_main:
                self._save(epoch, improved, val, pick, rng)
                if tb is not None:
                    for k, v in row.items():
                        if k != "epoch":
                            tb.add_scalar(k, float(v), epoch)
                    tb.flush()
                log(f"epoch {epoch + 1}/{cfg.epochs}: loss {losses['loss']:.4g}, lr {row['lr']:.3g}, "
                    + ", ".join(f"{w} PAG_uv {m['pag_uv_px512']:.2f} px PAG_d {m['pag_d_pct']:.1f}%"
                                + (f" IoU3D cube {m['cube_iou3d']:.3f} corners {m['iou3d']:.3f}" if self.cube else "")
                                for w, m in val.items())
                    + f", {seconds:.1f} s" + (" (best)" if improved else ""))
            d.barrier()
            done += 1
            if stop_after is not None and done >= stop_after and epoch + 1 < cfg.epochs:
                if d.is_main:
                    log(f"train: stopped after epoch {epoch + 1}; continue with --resume")
                return
        if tb is not None:
            tb.close()
        if d.is_main:
            self._finish()

    def _train_epoch(self, epoch: int) -> dict:
        cfg, d, plan = self.recipe.train, self.d, self.plan
        self.sampler.set_epoch(epoch)
        self.ddp_model.train()
        sums: dict[str, torch.Tensor] = {}
        weights: dict[str, float] = {}
        n_micro = 0
        self.optimizer.zero_grad(set_to_none=True)
        with progress_bar(plan.samples_per_epoch if d.is_main else None, f"epoch {epoch + 1}/{cfg.epochs}",
                          "samples") as bar:
            for i, batch in enumerate(self.train_loader):
                # The batched half of the augmentation (turn, mirror, noise, masks) on the device.
                b = apply_batch(self._with_targets(batch), self.device)
                last_micro = (i + 1) % plan.accum == 0
                sync = self.ddp_model.no_sync() if d.enabled and not last_micro else nullcontext()
                with sync:
                    with self.amp.autocast():
                        outputs = self.ddp_model(*model_inputs(b, self.cube))
                        terms = self.criterion(outputs, b, epoch, cfg.epochs)
                    loss = terms["total"]
                    self._check_finite(loss, epoch, i, batch)
                    self.scaler.scale(loss / plan.accum).backward()
                if last_micro:
                    self.scaler.unscale_(self.optimizer)
                    torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.clip_grad_norm)
                    self.scaler.step(self.optimizer)
                    self.scaler.update()
                    self.optimizer.zero_grad(set_to_none=True)
                    if self.ema is not None:
                        self.ema.update(self.model)
                    self.scheduler.step()
                for k, v in terms.items():
                    if torch.is_tensor(v):
                        sums[k] = sums.get(k, 0.0) + v.detach().float()
                    else:
                        weights[k] = float(v)   # loss weights: constant within an epoch
                n_micro += 1
                if d.is_main:
                    bar.advance(len(batch["row"]) * d.world_size, loss=float(loss.detach()))
        keys = list(sums)
        totals = d.all_reduce_sum(torch.stack([sums[k].cpu().double() for k in keys]
                                              + [torch.tensor(float(n_micro), dtype=torch.float64)]))
        means = {("loss" if k == "total" else k): float(totals[j] / totals[-1]) for j, k in enumerate(keys)}
        return {**means, **weights}

    def _check_finite(self, loss: torch.Tensor, epoch: int, micro: int, batch: dict) -> None:
        bad = torch.tensor([0.0 if torch.isfinite(loss.detach()).item() else 1.0])
        bad_any = self.d.all_reduce_sum(bad)
        if bad_any.item() == 0:
            return
        step = epoch * self.plan.steps_per_epoch + micro // self.plan.accum
        ids = batch["ann_id"].tolist() if bad.item() else "on another rank"
        last = self.out / LAST_WEIGHTS
        good = f"{last} (epoch {int(self.rows[-1]['epoch']) + 1})" if self.rows and last.is_file() else "none yet"
        raise MocaError(f"{self.out}: non-finite loss ({float(loss.detach())}) at epoch {epoch + 1}, optimizer step "
                        f"{step}, micro-batch {micro}; batch ann_id {ids}; last good checkpoint: {good}")

    def _gather_rng(self) -> list:
        state = rng_state()
        if not self.d.enabled:
            return [state]
        states = [None] * self.d.world_size
        dist.all_gather_object(states, state)
        return states

    def _meta(self, epoch: int, weights: str) -> dict:
        return {"epoch": str(epoch), "weights": weights, "recipe": dump_yaml(self.recipe)}

    def _save(self, epoch: int, improved: bool, val: dict, pick: str, rng: list) -> None:
        out = self.out
        _write_results(out / RESULTS_FILE, self.rows)
        _plot(out, self.rows)
        save_checkpoint(out / LAST_WEIGHTS, self.model, self.recipe.model, self._meta(epoch, "online"))
        if improved:
            chosen = self.ema.module if pick == "ema" else self.model
            save_checkpoint(out / BEST_WEIGHTS, chosen, self.recipe.model, self._meta(epoch, pick))
        state = {"epoch": epoch, "world_size": self.d.world_size, "model": self.model.state_dict(),
                 "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                 "scaler": self.scaler.state_dict(), "ema": self.ema.state_dict() if self.ema else None,
                 "sampler": self.sampler.state_dict(), "rng": rng, "best": self.best}
        _atomic_torch_save(state, out / LAST_STATE)

    def _finish(self) -> None:
        inputs = [input_ref("prepared", self.prepared, "prepared"),
                  input_ref("features", self.features_dir, "features")]
        if self.init is not None:
            inputs.append(input_ref("init", self.init))
        last = self.rows[-1]
        write_manifest(self.out, "train", to_dict(self.recipe), inputs,
                       stats={"epochs": len(self.rows), "best": self.best,
                              "final": {k: v for k, v in last.items()}})
        score = (f"val IoU3D of the cube {self.best['val_cube_iou3d']:.3f}" if self.cube
                 else f"val PAG_uv {self.best['val_pag_uv_px512']:.2f} px")
        log(f"train: done; best {self.best['weights']} weights of epoch {self.best['epoch'] + 1} "
            f"({score}) in {self.out / BEST_WEIGHTS}")
