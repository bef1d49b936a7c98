"""MoCA3D network speed and memory on this machine: forward (eval, no_grad) and forward+backward
(train mode, with the loss) per sample, at batch 1 and 8, fp32 and bf16 autocast, for the paper's
model and the demo recipe's model; plus the attention implementation at the paper's size.

Memory is the peak resident set size (resource.getrusage ru_maxrss) above the level after the
model and its inputs are in place (before the first forward), measured in a fresh process per
case (maxrss only ever grows, so each case needs its own process). It therefore counts activations
and autograd buffers plus allocator growth, not the weights. tracemalloc does not see torch's
allocations, and torch.cuda memory stats do not exist on CPU.

Attention: `need_weights=False` (what the model uses) sends nn.MultiheadAttention through
scaled_dot_product_attention; `need_weights=True` is the reference's call, which also builds the
head-averaged attention map. The fixture test (tests/test_model.py) checks the SDPA path against
the reference's outputs.

    python benchmarks/model.py [--repeats 3] [--threads N] [--device cpu|cuda] [--quick] [--models paper,demo]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

import torch
from rich.table import Table

from moca3d_cli.config import load_sections
from moca3d_cli.console import log, print_table
from moca3d_cli.devices import resolve_device
from moca3d_cli.losses import LossConfig, MoCA3DLoss
from moca3d_cli.model import MoCA3DConfig, build_model, transformer


def _config(name: str) -> MoCA3DConfig:
    return load_sections("omni3d_paper" if name == "paper" else "demo", None, {"model": MoCA3DConfig})["model"]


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


def run_case(model_name: str, batch: int, dtype: str, attention: str, repeats: int, device_name: str) -> dict:
    """One case in this process: {"fwd_ms", "fwdbwd_ms" (per sample), "fwd_mb", "fwdbwd_mb"}."""
    if attention == "weights":
        transformer._attend = lambda attn, q, k, v, key_padding_mask=None: attn(
            q, k, v, key_padding_mask=key_padding_mask)[0]
    device = resolve_device(device_name)
    cfg = _config(model_name)
    model = build_model(cfg).to(device)
    criterion = MoCA3DLoss(load_sections("omni3d_paper", None, {"loss": LossConfig})["loss"], cfg.input_size)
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--quick", action="store_true", help="batch 1 only, fp32 only")
    ap.add_argument("--models", default="paper,demo", help="comma-separated: paper, demo")
    ap.add_argument("--case", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.case:
        print(json.dumps(run_case(*json.loads(args.case), args.repeats, args.device)))
        return

    cases = [("paper", b, dt, "sdpa") for b in (1, 8) for dt in ("fp32", "bf16")]
    cases += [("demo", b, dt, "sdpa") for b in (1, 8) for dt in ("fp32", "bf16")]
    cases += [("paper", b, "fp32", "weights") for b in (1, 8)]
    if args.quick:
        cases = [c for c in cases if c[1] == 1 and c[2] == "fp32"]
    cases = [c for c in cases if c[0] in args.models.split(",")]
    table = Table(title=f"MoCA3D model, {args.device}, {args.threads or torch.get_num_threads()} threads, "
                        f"torch {torch.__version__} (per sample; memory = peak RSS above the loaded model)")
    for col in ("model", "params", "batch", "dtype", "attention", "fwd ms", "fwd+bwd ms", "fwd MB", "fwd+bwd MB"):
        table.add_column(col, justify="right" if col not in ("model", "dtype", "attention") else "left")
    params = {name: sum(p.numel() for p in build_model(_config(name)).parameters()) for name in ("paper", "demo")}
    for i, case in enumerate(cases, 1):
        log(f"case {i}/{len(cases)}: {' '.join(map(str, case))}")
        cmd = [sys.executable, __file__, "--case", json.dumps(list(case)), "--repeats", str(args.repeats),
               "--device", args.device] + (["--threads", str(args.threads)] if args.threads else [])
        res = json.loads(
            subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip().splitlines()[-1])
        name, batch, dtype, attention = case
        table.add_row(name, f"{params[name]:,}", str(batch), dtype,
                      "SDPA (need_weights=False)" if attention == "sdpa" else "MHA need_weights=True",
                      f"{res['fwd_ms']:.1f}", f"{res['fwdbwd_ms']:.1f}", f"{res['fwd_mb']:.0f}",
                      f"{res['fwdbwd_mb']:.0f}")
    print_table(table)


if __name__ == "__main__":
    main()
