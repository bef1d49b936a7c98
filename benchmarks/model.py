"""MoCA3D network speed and memory on this machine: forward (eval, no_grad) and forward+backward
(train mode, with the loss) per sample, at batch 1 and 8, fp32 and bf16 autocast, for the paper's
model and the demo recipe's model.

Memory is the peak resident set size (resource.getrusage ru_maxrss) above the level after the
model and its inputs are in place (before the first forward), measured in a fresh process per
case (maxrss only ever grows, so each case needs its own process). It therefore counts activations
and autograd buffers plus allocator growth, not the weights. tracemalloc does not see torch's
allocations, and torch.cuda memory stats do not exist on CPU.

`--against REV` compares this tree with an earlier commit on the same weights: the paper model's
eval forward and training step (forward + loss + backward + AdamW), batch 8, fp32, one thread, each
measurement in a fresh process, A (this tree) and B (REV, checked out with `git worktree add
/tmp/ref-SHA SHA`, imported through PYTHONPATH) interleaved round by round, so that a machine shared
with other work slows both alike; it prints each round's time ratio A / B, of the wall clock and of
the process CPU time (on a busy machine the CPU time is the steadier one), and their medians.
Every run prints the kernels it ran: the CPU capability, whether bf16 is native (the `auto` dtypes
choose fp32 where it is not), the attention kernels seen in eval and in training.

    python benchmarks/model.py [--repeats 3] [--threads N] [--device cpu|cuda] [--quick] [--models paper,demo]
    python benchmarks/model.py --against $(git merge-base HEAD main) [--rounds 3] [--batch 8]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch
from rich.table import Table

from moca3d_cli.config.model import MoCA3DConfig
from moca3d_cli.config.train import LossConfig
from moca3d_cli.console import log, print_table
from moca3d_cli.devices import resolve_device
from moca3d_cli.model import build_model
from moca3d_cli.model.losses import MoCA3DLoss
from moca3d_cli.recipe_loader import load_sections

ROOT = Path(__file__).resolve().parents[1]


def _config(name: str) -> MoCA3DConfig:
    return load_sections("omni3d_paper" if name == "paper" else "demo", None, {"model": MoCA3DConfig})["model"]


def _paper_loss(input_size: int) -> MoCA3DLoss:
    """The paper's loss; an earlier tree (`--against`) built it from dataclass defaults, without the frame size."""
    cfg = load_sections("omni3d_paper", None, {"loss": LossConfig})["loss"]
    try:
        return MoCA3DLoss(cfg, input_size)
    except TypeError:
        return MoCA3DLoss(cfg)


def _inputs(cfg: MoCA3DConfig, batch: int, device):
    g = torch.Generator().manual_seed(0)
    grid = cfg.feature_grid
    features = torch.randn(batch, cfg.feature_channels, grid, grid, generator=g)
    xy = 0.2 + 0.3 * torch.rand(batch, 2, generator=g)
    box = torch.cat([xy, xy + 0.3], dim=1)
    mask = torch.zeros(batch, cfg.input_size, cfg.input_size, dtype=torch.bool)
    mask[:, : cfg.input_size // 8] = True
    targets = {"padding_mask": mask, "corners_norm": box[:, None, :2] + 0.3 * torch.rand(batch, 8, 2, generator=g),
               "depth_virtual": 1 + 30 * torch.rand(batch, 8, generator=g)}
    move = lambda t: t.to(device)  # noqa: E731
    return move(features), move(box), move(mask), {k: move(v) for k, v in targets.items()}


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kilobytes


def run_case(model_name: str, batch: int, dtype: str, repeats: int, device_name: str) -> dict:
    """One case in this process: {"fwd_ms", "fwdbwd_ms" (per sample), "fwd_mb", "fwdbwd_mb"}."""
    device = resolve_device(device_name)
    cfg = _config(model_name)
    model = build_model(cfg).to(device)
    criterion = _paper_loss(cfg.input_size)
    features, box, mask, targets = _inputs(cfg, batch, device)
    autocast = torch.autocast(device.type, dtype=torch.bfloat16, enabled=dtype == "bf16")
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)

    def forward():
        model.eval()
        with torch.no_grad(), autocast:
            model(features, box, mask)

    def forward_backward():
        model.train()
        with autocast:
            loss = criterion(model(features, box, mask), targets, epoch=10, num_epochs=120)["total"]
        loss.backward()
        model.zero_grad(set_to_none=True)

    def timed(fn):
        fn()  # warm-up
        times = []
        for _ in range(repeats):
            sync()
            t0 = time.perf_counter()
            fn()
            sync()
            times.append(time.perf_counter() - t0)
        return statistics.median(times) * 1000 / batch

    base = _maxrss_mb()
    fwd_ms = timed(forward)
    fwd_mb = _maxrss_mb() - base
    fwdbwd_ms = timed(forward_backward)  # its peak is above the forward's, so maxrss now shows it
    return {"fwd_ms": fwd_ms, "fwdbwd_ms": fwdbwd_ms, "fwd_mb": fwd_mb, "fwdbwd_mb": _maxrss_mb() - base}


def kernels(device_name: str = "cpu") -> str:
    """One line: CPU capability, threads, bf16 nativeness (what `auto` picks) and the attention
    kernels one eval forward and one training forward of a small model ran (profiler op names)."""
    from torch.profiler import profile

    from moca3d_cli.model.backbone import resolve_dtype

    device = resolve_device(device_name)
    cfg = dataclasses.replace(_config("paper"), feature_channels=32, d_model=64, nhead=2, encoder_layers=1,
                              decoder_layers=1, dim_feedforward=64)
    model = build_model(cfg).to(device)
    features, box, mask, _ = _inputs(cfg, 1, device)
    seen = {}
    for mode in ("eval", "train"):
        model.train(mode == "train")
        with profile() as prof, torch.set_grad_enabled(mode == "train"):
            model(features, box, mask)
        names = {e.key for e in prof.key_averages()}
        fused = sorted(n.removeprefix("aten::_scaled_dot_product_") for n in names
                       if n.startswith("aten::_scaled_dot_product_") and not n.endswith("_math"))
        if "aten::_scaled_dot_product_attention_math" in names:
            fused.append("math fallback (unfused)")
        seen[mode] = "+".join(fused) or ("explicit softmax (bmm)" if "aten::_softmax" in names else "none")
    auto = resolve_dtype("auto", device)
    capability = torch.backends.cpu.get_cpu_capability() if device.type == "cpu" else torch.cuda.get_device_name()
    return (f"kernels: {device.type} {capability}, {torch.get_num_threads()} threads, torch {torch.__version__}; "
            f"bf16 {'native' if auto == torch.bfloat16 else 'not native (auto dtypes: fp32)'}; "
            f"attention eval: {seen['eval']}, train: {seen['train']}")


def run_step(which: str, batch: int, repeats: int, weights: str) -> tuple[float, float]:
    """(wall, CPU) seconds (median of `repeats`, after a warm-up) of one paper-model eval forward or training
    step (forward + loss + backward + AdamW) at `batch`, fp32, on the weights in `weights`."""
    cfg = _config("paper")
    model = build_model(cfg)
    model.load_state_dict(torch.load(weights))
    criterion = _paper_loss(cfg.input_size)
    features, box, mask, targets = _inputs(cfg, batch, "cpu")
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
    torch.manual_seed(0)

    def step(n=batch):
        if which == "eval":
            model.eval()
            with torch.no_grad():
                model(features[:n], box[:n], mask[:n])
            return
        model.train()
        criterion(model(features[:n], box[:n], mask[:n]), {k: v[:n] for k, v in targets.items()}, epoch=10,
                  num_epochs=120)["total"].backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    step(1)  # warm-up (kernels chosen, optimizer state allocated) at batch 1: a batch-8 step is minutes on a busy CPU
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        step()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def _checkout(rev: str) -> Path:
    sha = subprocess.run(["git", "rev-parse", rev], cwd=ROOT, check=True, capture_output=True,
                         text=True).stdout.strip()
    tree = Path(f"/tmp/ref-{sha}")
    if not (tree / "moca3d_cli").is_dir():
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), sha], cwd=ROOT, check=True,
                       capture_output=True)
    return tree


def against(rev: str, rounds: int, batch: int, repeats: int) -> None:
    """A (this tree) vs B (`rev`), interleaved A, B per case and round, one thread, fresh processes."""
    import tempfile

    tree = _checkout(rev)
    weights = Path(tempfile.mkdtemp(prefix="moca3d_bench_")) / "paper.pt"
    torch.manual_seed(0)
    torch.save(build_model(_config("paper")).state_dict(), weights)
    sides = {"A": ROOT, "B": tree}
    for name, root in sides.items():
        line = subprocess.run([sys.executable, __file__, "--kernels"], check=True, capture_output=True, text=True,
                              env={**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"}).stdout
        log(f"{name} ({root}): {line.strip()}")
    # One thread: the process's CPU time is its compute, whatever else the machine runs; the wall
    # time on a busy machine also counts the time it waited for a core.
    ratios: dict[str, list[tuple[float, float]]] = {"eval": [], "train": []}
    rows = []
    for r in range(1, rounds + 1):
        for which in ("eval", "train"):
            seconds = {}
            for name, root in sides.items():
                cmd = [sys.executable, __file__, "--step", which, "--batch", str(batch), "--repeats", str(repeats),
                       "--weights", str(weights)]
                out = subprocess.run(cmd, check=True, capture_output=True, text=True,
                                     env={**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"})
                seconds[name] = tuple(map(float, out.stdout.strip().splitlines()[-1].split()))
            (wall_a, cpu_a), (wall_b, cpu_b) = seconds["A"], seconds["B"]
            ratios[which].append((wall_a / wall_b, cpu_a / cpu_b))
            rows.append((str(r), which, f"{wall_a:.2f}", f"{wall_b:.2f}", f"{wall_a / wall_b:.3f}", f"{cpu_a:.2f}",
                         f"{cpu_b:.2f}", f"{cpu_a / cpu_b:.3f}"))
            log(f"round {r} {which}: " + ", ".join(rows[-1][2:]))
    table = Table(title=f"paper model, batch {batch}, fp32, 1 thread: A = {ROOT.name} vs B = {rev} ({tree}); "
                        f"load average {os.getloadavg()[0]:.1f} at the end")
    for col in ("round", "case", "A wall s", "B wall s", "A/B wall", "A CPU s", "B CPU s", "A/B CPU"):
        table.add_column(col, justify="right")
    names = {"eval": "eval forward", "train": "training step"}
    for row in rows:
        table.add_row(row[0], names[row[1]], *row[2:])
    for which in ("eval", "train"):
        table.add_row("median", names[which], "", "", f"{statistics.median(r[0] for r in ratios[which]):.3f}", "", "",
                      f"{statistics.median(r[1] for r in ratios[which]):.3f}")
    print_table(table)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--quick", action="store_true", help="batch 1 only, fp32 only")
    ap.add_argument("--models", default="paper,demo", help="comma-separated: paper, demo")
    ap.add_argument("--against", metavar="REV", help="compare with this git revision (interleaved, 1 thread)")
    ap.add_argument("--rounds", type=int, default=3, help="with --against: A, B rounds")
    ap.add_argument("--batch", type=int, default=8, help="with --against: batch size")
    ap.add_argument("--case", help=argparse.SUPPRESS)
    ap.add_argument("--step", choices=("eval", "train"), help=argparse.SUPPRESS)
    ap.add_argument("--weights", help=argparse.SUPPRESS)
    ap.add_argument("--kernels", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.kernels:
        print(kernels(args.device))
        return
    if args.step:
        print(*run_step(args.step, args.batch, args.repeats, args.weights))
        return
    if args.against:
        against(args.against, args.rounds, args.batch, 1 if args.repeats == 3 else args.repeats)
        return
    if args.case:
        print(json.dumps(run_case(*json.loads(args.case), args.repeats, args.device)))
        return

    cases = [("paper", b, dt) for b in (1, 8) for dt in ("fp32", "bf16")]
    cases += [("demo", b, dt) for b in (1, 8) for dt in ("fp32", "bf16")]
    if args.quick:
        cases = [c for c in cases if c[1] == 1 and c[2] == "fp32"]
    cases = [c for c in cases if c[0] in args.models.split(",")]
    log(kernels(args.device))
    table = Table(title=f"MoCA3D model, {args.device}, {args.threads or torch.get_num_threads()} threads, "
                        f"torch {torch.__version__} (per sample; memory = peak RSS above the loaded model)")
    for col in ("model", "params", "batch", "dtype", "fwd ms", "fwd+bwd ms", "fwd MB", "fwd+bwd MB"):
        table.add_column(col, justify="right" if col not in ("model", "dtype") else "left")
    params = {name: sum(p.numel() for p in build_model(_config(name)).parameters()) for name in ("paper", "demo")}
    for i, case in enumerate(cases, 1):
        log(f"case {i}/{len(cases)}: {' '.join(map(str, case))}")
        cmd = [sys.executable, __file__, "--case", json.dumps(list(case)), "--repeats", str(args.repeats),
               "--device", args.device] + (["--threads", str(args.threads)] if args.threads else [])
        res = json.loads(
            subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1])
        name, batch, dtype = case
        table.add_row(name, f"{params[name]:,}", str(batch), dtype, f"{res['fwd_ms']:.1f}", f"{res['fwdbwd_ms']:.1f}",
                      f"{res['fwd_mb']:.0f}", f"{res['fwdbwd_mb']:.0f}")
    print_table(table)


if __name__ == "__main__":
    main()
