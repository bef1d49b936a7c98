"""Training throughput in feature mode, samples/s:

(a) the data pipeline alone with 0 and 2 DataLoader workers, on ViT-L-sized features (1024 × 32 × 32
    float16 for the paper's model) — target ≥ 300 samples/s: HDF5 read + per-sample augmentation
    (labels, drawn parameters) in the workers, collate, then the batched augmentation step
    (augment.apply_batch: rotation/flip/noise of the maps, the 512² masks) on --device, as training
    runs it. Besides wall-clock samples/s it reports the CPU time of all processes (main + workers)
    per sample and the rate that CPU time allows on this machine's cores: on a machine shared with
    other jobs the wall clock measures the neighbours too;
(b) one optimizer step (forward, loss, backward, AdamW) for the paper's model and the demo model,
    on batches already in memory;
(c) both together: the loader feeding the step, as `moca3d train` runs it.

The data is real: synth -> prepare (the demo recipe), and a feature store in the real HDF5 layout
holding random values at the paper's size for those images.

    python benchmarks/train.py [--device cpu|cuda] [--batches 20] [--steps 5] [--images 48] [--parts abc]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from fixtures_pipeline import build_pipeline  # noqa: E402  (the tests' synth -> prepare -> features chain)

from moca3d_cli.console import print_table  # noqa: E402
from moca3d_cli.data.augment import FeatureAugment, apply_batch  # noqa: E402
from moca3d_cli.data.dataset import EpochSampler, FeatureSamples  # noqa: E402
from moca3d_cli.data.features import FeatureReader, StoreWriter  # noqa: E402
from moca3d_cli.data.samples import read_samples  # noqa: E402
from moca3d_cli.devices import resolve_device  # noqa: E402
from moca3d_cli.model import build_model  # noqa: E402
from moca3d_cli.model.losses import MoCA3DLoss  # noqa: E402
from moca3d_cli.stages.train import load_recipe  # noqa: E402
from moca3d_cli.stages.train.optim import param_groups, resolve_amp  # noqa: E402


def random_store(path: Path, channels: int, file_paths: list[str], seed: int = 0) -> FeatureReader:
    """A feature store in the real layout with N(0, 1) maps of `channels` channels, one per image."""
    num_images = len(file_paths)
    StoreWriter.create(path, file_paths, channels, (32, 32), {"backbone": "random-benchmark"})
    writer = StoreWriter(path)
    rng = np.random.default_rng(seed)
    for start in range(0, num_images, 8):
        rows = list(range(start, min(start + 8, num_images)))
        writer.write(rows, rng.standard_normal((len(rows), channels, 32, 32), dtype=np.float32).astype(np.float16))
        writer.record(rows, {})
    writer.close()
    return FeatureReader(path)


def loader(samples, reader, recipe, batch_size: int, workers: int, length: int):
    sampler = EpochSampler(samples.dataset, samples.image_index, length, seed=0)
    sampler.set_epoch(recipe.aug.noise_start_epoch)          # every augmentation on
    ds = FeatureSamples(samples, reader, FeatureAugment(recipe.aug), seed=0)
    return torch.utils.data.DataLoader(ds, batch_size=batch_size, sampler=sampler, num_workers=workers,
                                       persistent_workers=workers > 0, drop_last=True)


def _cpu_seconds(pids: list[int]) -> float:
    """utime + stime of other processes (the DataLoader workers), from /proc."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        total += (int(fields[11]) + int(fields[12])) / tick
    return total


def time_loader(dl, batches: int, device, batched: bool = True) -> tuple[float, float]:
    """(wall-clock samples/s, CPU seconds of all processes per sample) of loader (+ batched step)."""
    finish = (lambda b: apply_batch(b, device)) if batched else (lambda b: b)
    it = iter(dl)
    finish(next(it))                                         # worker start-up and first open are not throughput
    sync(device)
    pids = [w.pid for w in getattr(it, "_workers", [])]
    t0, c0, w0 = time.perf_counter(), time.process_time(), _cpu_seconds(pids)
    n = 0
    for _ in range(batches):
        n += len(finish(next(it))["row"])
    sync(device)
    wall = time.perf_counter() - t0
    cpu = time.process_time() - c0 + _cpu_seconds(pids) - w0
    return n / wall, cpu / n


def make_step(recipe, device):
    model = build_model(recipe.model).to(device).train()
    cfg = recipe.train
    opt = torch.optim.AdamW([{k: v for k, v in g.items() if k != "names"} for g in
                             param_groups(model, cfg.lr, cfg.weight_decay, cfg.lr_multipliers, cfg.no_decay)])
    criterion = MoCA3DLoss(recipe.loss, recipe.model.input_size)
    amp = resolve_amp(cfg.amp, device)

    def step(batch):
        b = apply_batch(batch, device)                       # moves a batch that already had it
        with amp.autocast():
            out = model(b["features"], b["box_norm"], b["padding_mask"])
            loss = criterion(out, b, 10, cfg.epochs)["total"]
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip_grad_norm)
        opt.step()
        opt.zero_grad(set_to_none=True)
        return float(loss.detach())
    return step


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def time_steps(step, batches, device) -> float:
    step(batches[0])
    sync(device)
    t0 = time.perf_counter()
    n = 0
    for b in batches[1:]:
        step(b)
        n += len(b["row"])
    sync(device)
    return n / (time.perf_counter() - t0)


def time_together(step, dl, steps: int, device) -> float:
    it = iter(dl)
    step(next(it))
    sync(device)
    t0 = time.perf_counter()
    n = 0
    for _ in range(steps):
        b = next(it)
        step(b)
        n += len(b["row"])
    sync(device)
    return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None)
    ap.add_argument("--batches", type=int, default=20, help="batches timed for the data pipeline")
    ap.add_argument("--steps", type=int, default=5, help="optimizer steps timed per model")
    ap.add_argument("--images", type=int, default=48, help="synthetic images (the feature store holds one map each)")
    ap.add_argument("--parts", default="abc", help="which measurements: any of a, b, c")
    args = ap.parse_args()
    device = resolve_device(args.device)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        p = build_pipeline(tmp, images=args.images)
        samples = read_samples(p.prepared, "train")
        paper, demo = load_recipe("omni3d_paper"), load_recipe("demo")
        stores = {c: random_store(tmp / f"features_{c}.h5", c, samples.file_path.tolist())
                  for c in {paper.model.feature_channels, demo.model.feature_channels}}
        reader = stores[paper.model.feature_channels]
        cores = len(os.sched_getaffinity(0))
        table = Table(title=f"moca3d train throughput ({device}, torch {torch.__version__}, "
                            f"{torch.get_num_threads()} threads), samples/s")
        for col in ("measurement", "batch", "workers", "samples/s", "CPU ms/sample",
                    f"CPU-bound samples/s ({cores} cores)"):
            table.add_column(col, justify="right" if col != "measurement" else "left")
        bs = paper.train.batch_size
        for batched, workers in [(b, w) for b in (True, False) for w in (0, 2)] if "a" in args.parts else ():
            dl = loader(samples, reader, paper, bs, workers, bs * (args.batches + 1))
            rate, cpu = time_loader(dl, args.batches, device, batched)
            # The last column: what the measured CPU time allows if the cores were this job's alone.
            # Without the batched step: the CPU's share when that step runs on the training GPU.
            what = "HDF5 read + worker aug + collate" + (" + batched aug" if batched else " (batched aug on the GPU)")
            table.add_row(f"(a) data pipeline: {what}", str(bs), str(workers),
                          f"{rate:.0f}", f"{cpu * 1e3:.2f}", f"{cores / cpu:.0f}")
        # The paper's model trains at batch 2 here: at 8 its CPU activations need ~10 GB.
        for name, recipe, batch in (("paper model", paper, 2), ("demo model", demo, demo.train.batch_size)) \
                if set("bc") & set(args.parts) else ():
            reader = stores[recipe.model.feature_channels]
            name += f" ({sum(q.numel() for q in build_model(recipe.model).parameters()) / 1e6:.2f}M, " \
                    f"{recipe.model.feature_channels} ch)"
            step = make_step(recipe, device)
            if "b" in args.parts:
                batches = [apply_batch(x, device)
                           for x in loader(samples, reader, recipe, batch, 0, batch * (args.steps + 1))]
                table.add_row(f"(b) training step, {name}", str(batch), "-", f"{time_steps(step, batches, device):.1f}")
            if "c" in args.parts:
                dl = loader(samples, reader, recipe, batch, 2, batch * (args.steps + 2))
                table.add_row(f"(c) pipeline + step, {name}", str(batch), "2",
                              f"{time_together(step, dl, args.steps, device):.1f}")
        print_table(table)


if __name__ == "__main__":
    main()
