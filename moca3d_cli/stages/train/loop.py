"""The training loop: the network, optimizer, schedule, scaler and EMA built from a recipe, the epochs
(train, validate EMA and online weights, keep the better as best), and resuming them bit-identically.

Under `torchrun` every rank trains on its shard of each epoch; rank 0 writes the run folder (rundir.py).
"""

from __future__ import annotations

import time
from contextlib import nullcontext
from pathlib import Path

import torch
import torch.distributed as dist

from ...artifacts import check_made_from, out_lock
from ...console import log, progress_bar
from ...data.augment import apply_batch
from ...distributed import Dist, init_distributed, shutdown_distributed
from ...errors import MocaError
from ...hub import resolve_checkpoint
from ...inference import model_inputs, run_batch
from ...metrics import CUBE_VAL, METRIC_TABLE, VAL, instance_metrics, project_letterboxed, shown
from ...model import MoCA3DCube, build_criterion, build_model, has_cube_head, load_cube_model, load_model, unwrap
from ...model.checkpoint import check_state_dict
from ...recipe_loader import dump_yaml
from . import rundir
from .optim import ModelEma, build_scheduler, param_groups, resolve_amp, rng_state, seed_everything, set_rng_state
from .plan import loaders, plan, read_data
from .train_recipe import TrainRecipe, cube_recipe, resolve_run


def val_metrics(cube: bool) -> tuple[str, ...]:
    """What validation computes (results.csv's val_<key>_<weights>), for MoCA3D-Cube also of its box (cube_<key>)."""
    return tuple(m.key for m in shown(VAL)) + tuple(f"cube_{m.key}" for m in shown(CUBE_VAL) if cube)


def best_metric(model) -> tuple[str, float]:
    """The validation metric that picks the best weights and its sign (lower signed value is better): PAG_uv
    for MoCA3D, the IoU3D of its box for MoCA3D-Cube (as the reference)."""
    key = "cube_iou3d" if isinstance(unwrap(model), MoCA3DCube) else "pag_uv_px512"
    return key, -1.0 if METRIC_TABLE[key.removeprefix("cube_")].higher_is_better else 1.0


@torch.inference_mode()
def _validate(model, loader, device: torch.device, d: Dist) -> dict:
    """The means of val_metrics' metrics over the instances of every rank (for MoCA3D-Cube also of its box)."""
    was_training = model.training
    model.eval()
    cube = isinstance(unwrap(model), MoCA3DCube)
    keys = val_metrics(cube)
    sums = torch.zeros(len(keys) + 1, dtype=torch.float64)
    for batch in loader:
        out = run_batch(model, batch, device)
        frame_px = unwrap(model).config.input_size
        gt = (batch["corners_norm"].numpy() * frame_px, batch["depth_m"].numpy(),
              batch["K"].numpy(), batch["letterbox"].numpy(), batch["bbox3d_cam"].numpy())
        m = instance_metrics(out["corners_letterbox_px"], out["depths_m"], *gt, frame_px=frame_px)
        if cube:
            box = out["cube_corners_m"]
            mc = instance_metrics(*project_letterboxed(box, gt[2], gt[3]), *gt, pred_box_cam=box, frame_px=frame_px)
            m = {**m, **{f"cube_{k}": v for k, v in mc.items()}}
        sums += torch.tensor([float(m[k].sum()) for k in keys] + [len(batch["row"])], dtype=torch.float64)
    model.train(was_training)
    sums = d.all_reduce_sum(sums)
    n = max(float(sums[-1]), 1.0)
    return {k: float(sums[i]) / n for i, k in enumerate(keys)}


def run_train(recipe: TrainRecipe, prepared: Path, features: Path, out: Path, *, init: Path | None = None,
              resume: bool = False, stop_after: int | None = None) -> Path:
    """Train into `out`; returns `out`. `init`: a checkpoint path or a Hub id. `stop_after` ends this
    invocation after that many epochs, leaving a run that `resume=True` continues (for jobs with a time limit)."""
    init = None if init is None else resolve_checkpoint(init)
    d, device = init_distributed(recipe.train.device)
    trainer = None
    try:
        # rank 0 alone holds the run folder's lock: the other ranks of the same run write through it
        with out_lock(out) if d.is_main else nullcontext():
            trainer = _Trainer(Path(prepared), Path(features), Path(out), recipe, d, device, init, resume)
            trainer.fit(stop_after)
    finally:
        # close the store here: a traceback or a figure can keep the trainer alive after we return,
        # and an open read handle blocks a later writer of the same file
        if trainer is not None:
            trainer.reader.close()
        shutdown_distributed(d)
    return Path(out)


def run_train_command(recipe: str | None, overrides: list[str], flags: dict, out: Path | None, *, prepared: Path,
                      features: Path, init: Path | None, resume: bool, stop_after: int | None) -> Path:
    """`moca3d train`: the recipe and run folder its line names (train_recipe.resolve_run), then `run_train`."""
    cfg, out = resolve_run(recipe, overrides, flags, out, resume)
    return run_train(cfg, prepared, features, out, init=init, resume=resume, stop_after=stop_after)


class _Trainer:
    def __init__(self, prepared: Path, features: Path, out: Path, recipe: TrainRecipe, d: Dist,
                 device: torch.device, init: Path | None, resume: bool):
        self.prepared, self.features_dir, self.out, self.d, self.device, self.init = \
            prepared, features, out, d, device, init
        self.cube = recipe.train.task == "cube"
        check_made_from(features, "features", prepared, "prepared")
        state, replace = rundir.check_out(out, resume, d.world_size, recipe.train.epochs, d.is_main)
        if self.cube and state is None:
            recipe = cube_recipe(recipe, init)      # a resumed cube run's config.yaml already has it
        self.recipe = recipe
        self.plan = plan(recipe.train, d.world_size)
        self.data = read_data(prepared, features, recipe, d)
        self.reader = self.data.reader
        try:
            self._build_model(init)
            self._build_optimization()
            self.loaders = loaders(self.data, recipe, self.plan, d, device)
            self.start_epoch, self.rows, self.best = 0, [], None
            if state is not None:
                self._load_state(state)
        except BaseException:
            self.reader.close()
            raise
        if d.is_main:
            rundir.start_out(out, recipe, replace)
        d.barrier()

    def _build_model(self, init: Path | None) -> None:
        """The network (seeded per rank), the `--init` weights, its EMA, and the DDP wrapper."""
        cfg = self.recipe.train
        seed_everything(cfg.seed + self.d.rank)
        model = build_model(self.recipe.model)
        if self.cube:
            model = MoCA3DCube(model, self.recipe.cube)
        if init is not None:
            self._load_init(model, init)
        model.to(self.device)
        self.model = self.ddp_model = model
        if self.d.enabled:
            self.ddp_model = torch.nn.parallel.DistributedDataParallel(
                model, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        # after DDP has given every rank rank 0's weights: an EMA copied before would start from this
        # rank's own initialisation, and a resumed run (every rank loads rank 0's EMA) would differ
        self.ema = ModelEma(model, cfg.ema_decay) if cfg.ema_decay > 0 else None

    def _build_optimization(self) -> None:
        """AdamW over the reference's parameter groups, the warm-up + cosine schedule, AMP and the loss."""
        cfg = self.recipe.train
        groups = param_groups(self.model, cfg.lr, cfg.weight_decay, cfg.lr_multipliers, cfg.no_decay)
        self.optimizer = torch.optim.AdamW([{k: v for k, v in g.items() if k != "names"} for g in groups],
                                           lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.scheduler = build_scheduler(self.optimizer, self.plan.steps_per_epoch, cfg.warmup_epochs, cfg.epochs)
        self.amp = resolve_amp(cfg.amp, self.device)
        self.scaler = self.amp.scaler()
        self.criterion = build_criterion(self.model, self.recipe.loss, self.recipe.cube_loss)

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

    def _load_state(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        # LambdaLR restores its schedule object's fields too: a resume with another train.epochs would keep the
        # old length (and, past it, train at LR 0). The cosine follows the recipe's epochs from here on.
        sched = self.scheduler
        for schedule, group, base_lr in zip(sched.lr_lambdas, self.optimizer.param_groups, sched.base_lrs, strict=True):
            schedule.epochs = self.recipe.train.epochs
            group["lr"] = base_lr * schedule(sched.last_epoch)
        sched._last_lr = [group["lr"] for group in self.optimizer.param_groups]
        self.scaler.load_state_dict(state["scaler"])
        if self.ema is not None:
            self.ema.load_state_dict(state["ema"])
        self.loaders.sampler.load_state_dict(state["sampler"])
        set_rng_state(state["rng"][self.d.rank])
        self.start_epoch, self.best = state["epoch"] + 1, state["best"]
        self.rows = rundir.resumed_results(self.out, state["epoch"])

    def _with_targets(self, batch: dict) -> dict:
        """The ground truth the criterion takes beyond a training item's (the Cube loss's camera and 3D
        box): geometric augmentation is off in cube runs (load_recipe), so each sample's are its row's."""
        need = [k for k in self.criterion.TARGETS if k not in batch]
        if not need:
            return batch
        rows = batch["row"].numpy()
        return {**batch, **{k: torch.from_numpy(getattr(self.data.train, k)[rows]) for k in need}}

    # -- training -------------------------------------------------------------------------------------
    def fit(self, stop_after: int | None) -> None:
        cfg, d, plan = self.recipe.train, self.d, self.plan
        if d.is_main:
            log(f"train: {len(self.data.train)} train samples, {len(self.data.val)} val; "
                f"{plan.samples_per_epoch} samples/epoch = {plan.steps_per_epoch} steps × effective batch "
                f"{cfg.effective_batch_size} (= batch {cfg.batch_size} × accumulation {plan.accum} "
                f"× world {d.world_size}); "
                f"{self.amp.name} on {self.device}; sources {self.loaders.sampler.weights}")
        tb = rundir.tensorboard(self.out) if d.is_main else None
        try:
            for done, epoch in enumerate(range(self.start_epoch, cfg.epochs), start=1):
                self._epoch(epoch, tb)
                if stop_after is not None and done >= stop_after and epoch + 1 < cfg.epochs:
                    if d.is_main:
                        log(f"train: stopped after epoch {epoch + 1}; continue with --resume")
                    return
        finally:
            if tb is not None:
                tb.close()
        if d.is_main:
            self._finish()

    def _epoch(self, epoch: int, tb) -> None:
        """Train one epoch, validate both weights, record the row, and save (rank 0)."""
        d = self.d
        key, sign = best_metric(self.model)
        t0, cpu0 = time.perf_counter(), time.process_time()
        losses = self._train_epoch(epoch)
        train_seconds = time.perf_counter() - t0
        if self.ema is not None and d.enabled:
            # Each rank's EMA averages its own BatchNorm statistics; rank 0's is the one saved, so every
            # rank validates it and goes on from it (as a resumed run, which loads it on every rank, does).
            for t in self.ema.module.state_dict().values():
                dist.broadcast(t, src=0)
        val = {"ema": _validate(self.ema.module, self.loaders.val, self.device, d)} if self.ema else {}
        val["online"] = _validate(self.model, self.loaders.val, self.device, d)
        pick = min(val, key=lambda k: sign * val[k][key])
        row = {"epoch": epoch, "lr": self.optimizer.param_groups[0]["lr"], **losses}
        for which, m in val.items():
            row.update({f"val_{k}_{which}": v for k, v in m.items()})
        row["train_samples_per_s"] = self.plan.samples_per_epoch / train_seconds
        row["seconds"] = time.perf_counter() - t0
        row["cpu_s"] = time.process_time() - cpu0     # all of this process's threads: a run's CPU cost, resumes summed
        self.rows.append(row)
        improved = self.best is None or sign * val[pick][key] < sign * self.best[f"val_{key}"]
        if improved:
            self.best = {"epoch": epoch, "weights": pick, **{f"val_{k}": v for k, v in val[pick].items()}}
        rng = self._gather_rng()
        if d.is_main:
            self._save(epoch, pick if improved else None, rng)
            if tb is not None:
                rundir.log_scalars(tb, row)
            self._log_epoch(row, val, improved)
        d.barrier()

    def _log_epoch(self, row: dict, val: dict, improved: bool) -> None:
        log(f"epoch {row['epoch'] + 1}/{self.recipe.train.epochs}: loss {row['loss']:.4g}, lr {row['lr']:.3g}, "
            + ", ".join(f"{w} PAG_uv {m['pag_uv_px512']:.2f} px PAG_d {m['pag_d_pct']:.1f}%"
                        + (f" IoU3D cube {m['cube_iou3d']:.3f} corners {m['iou3d']:.3f}" if "cube_iou3d" in m else "")
                        for w, m in val.items())
            + f", {row['seconds']:.1f} s" + (" (best)" if improved else ""))

    def _train_epoch(self, epoch: int) -> dict:
        cfg, d, plan = self.recipe.train, self.d, self.plan
        self.loaders.sampler.set_epoch(epoch)
        self.ddp_model.train()
        sums: dict[str, torch.Tensor] = {}
        weights: dict[str, float] = {}
        n_micro = 0
        self.optimizer.zero_grad(set_to_none=True)
        with progress_bar(plan.samples_per_epoch if d.is_main else None, f"epoch {epoch + 1}/{cfg.epochs}",
                          "samples") as bar:
            for i, batch in enumerate(self.loaders.train):
                # The batched half of the augmentation (turn, mirror, noise, masks) on the device.
                b = apply_batch(self._with_targets(batch), self.device)
                last_micro = (i + 1) % plan.accum == 0
                sync = self.ddp_model.no_sync() if d.enabled and not last_micro else nullcontext()
                with sync:
                    with self.amp.autocast():
                        outputs = self.ddp_model(*model_inputs(self.model, b))
                        terms = self.criterion(outputs, b, epoch, cfg.epochs)
                    loss = terms["total"]
                    self._check_finite(loss, epoch, i, batch)
                    self.scaler.scale(loss / plan.accum).backward()
                if last_micro:
                    self._step()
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

    def _step(self) -> None:
        """One optimizer step on the accumulated gradients: clip, step, EMA, schedule."""
        self.scaler.unscale_(self.optimizer)
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.recipe.train.clip_grad_norm)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.optimizer.zero_grad(set_to_none=True)
        if self.ema is not None:
            self.ema.update(self.model)
        self.scheduler.step()

    def _check_finite(self, loss: torch.Tensor, epoch: int, micro: int, batch: dict) -> None:
        bad = torch.tensor([0.0 if torch.isfinite(loss.detach()).item() else 1.0])
        bad_any = self.d.all_reduce_sum(bad)
        if bad_any.item() == 0:
            return
        step = epoch * self.plan.steps_per_epoch + micro // self.plan.accum
        ids = batch["ann_id"].tolist() if bad.item() else "on another rank"
        last = self.out / rundir.LAST_WEIGHTS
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

    def _save(self, epoch: int, best: str | None, rng: list) -> None:
        """The epoch's files; `best` names the weights that became the best ("ema" or "online"), if any."""
        meta = {"epoch": str(epoch), "recipe": dump_yaml(self.recipe)}
        best_model = None
        if best is not None:
            best_model = (self.ema.module if best == "ema" else self.model, best)
        state = {"epoch": epoch, "world_size": self.d.world_size, "model": self.model.state_dict(),
                 "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                 "scaler": self.scaler.state_dict(), "ema": self.ema.state_dict() if self.ema else None,
                 "sampler": self.loaders.sampler.state_dict(), "rng": rng, "best": self.best}
        rundir.save_epoch(self.out, self.rows, self.recipe, self.model, best_model, meta, state)

    def _finish(self) -> None:
        rundir.finish(self.out, self.recipe, self.prepared, self.features_dir, self.init, self.rows, self.best)
        key, _ = best_metric(self.model)
        metric = METRIC_TABLE[key.removeprefix("cube_")]
        score = (f"val {metric.label}{' of the cube' * key.startswith('cube_')} {self.best[f'val_{key}']:.3g}"
                 f"{' ' + metric.unit if metric.unit else ''}")
        log(f"train: done; best {self.best['weights']} weights of epoch {self.best['epoch'] + 1} "
            f"({score}) in {self.out / rundir.BEST_WEIGHTS}")
