"""MoCA3D-Cube costs: what the adapter adds to a training step and to evaluation.

(a) the adapter alone (priors, RoI-Align of the decoder feature, MLP, box) + the Cube loss,
    forward and backward, on a paper-sized decoder feature (384 × 32 × 32);
(b) one joint fine-tuning step (MoCA3D + adapter, Cube loss, AdamW) against one MoCA3D step on its
    own loss, for the paper's network and the demo's;
(c) scoring a box in eval: the parametric box (no rectification) against rectified free corners.

Wall and CPU time are both printed (CPU time is steadier on a shared machine).

    python benchmarks/cube.py [--device cpu|cuda] [--batch 16] [--steps 3]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from rich.table import Table

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from moca3d_cli.config.model import MoCA3DConfig
from moca3d_cli.console import print_table  # noqa: E402
from moca3d_cli.data.synth_scenes import cuboid_corners, rotation  # noqa: E402
from moca3d_cli.devices import resolve_device  # noqa: E402
from moca3d_cli.inference import model_inputs  # noqa: E402
from moca3d_cli.metrics import instance_metrics, project_letterboxed  # noqa: E402
from moca3d_cli.model import MoCA3DCube, build_criterion, build_model  # noqa: E402
from moca3d_cli.model.cube import CubeHead  # noqa: E402
from moca3d_cli.model.cube_loss import CubeLoss  # noqa: E402
from moca3d_cli.stages.train import load_recipe  # noqa: E402
from moca3d_cli.stages.train.optim import param_groups  # noqa: E402

PAPER = load_recipe("omni3d_paper")  # the adapter's and the losses' settings


def boxes(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.stack([cuboid_corners([rng.uniform(-3, 3), rng.uniform(0, 1.5), rng.uniform(5, 40)],
                                    rng.uniform(0.5, 4.0, 3), rotation(rng.uniform(-math.pi, math.pi), 0.0, 0.0))
                     for _ in range(n)])


def batch(n: int, channels: int, device, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    W, H, f = 1242, 375, 721.5
    scale = 512 / W
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], dtype=torch.float32).expand(n, 3, 3).clone()
    mask = torch.zeros(n, 512, 512, dtype=torch.bool)
    mask[:, :178] = True
    mask[:, 178 + 155:] = True
    gt = torch.tensor(boxes(n, seed), dtype=torch.float32)
    b = {"features": torch.randn(n, channels, 32, 32, generator=g), "padding_mask": mask,
         "box_norm": torch.tensor([[0.3, 0.4, 0.6, 0.6]]).expand(n, 4).clone(),
         "corners_norm": torch.rand(n, 8, 2, generator=g) * 0.3 + 0.35,
         "depth_virtual": torch.rand(n, 8, generator=g) * 10 + 5, "K": K,
         "letterbox": torch.tensor([[scale, 0.0, 178.0, 0.0]]).expand(n, 4).clone(),
         "virtual_per_m": torch.full((n,), H / f), "bbox3d_cam": gt}
    return {k: v.to(device) for k, v in b.items()}


def timed(fn, steps: int, device) -> tuple[float, float]:
    fn()                                                   # warm-up
    if device.type == "cuda":
        torch.cuda.synchronize()
    w, c = time.perf_counter(), time.process_time()
    for _ in range(steps):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - w) / steps, (time.process_time() - c) / steps


def adapter_case(n: int, steps: int, device):
    mc = PAPER.model   # the paper's sizes, from the recipe
    head = CubeHead(PAPER.cube, mc.d_model, mc.input_size, mc.patch_size).to(device).train()
    b = batch(n, 8, device)
    corners = torch.rand(n, 8, 2, device=device) * 400 + 400
    depths = torch.rand(n, 8, device=device) * 20 + 5
    feat = torch.randn(n, mc.d_model, mc.feature_grid, mc.feature_grid, device=device, requires_grad=True)
    loss = CubeLoss(PAPER.cube_loss)

    def step():
        out = head(corners, depths, b["K"], feat, b["box_norm"])
        loss(out, b)["total"].backward()
    return timed(step, steps, device)


def train_step(config: MoCA3DConfig, cube: bool, n: int, steps: int, device):
    torch.manual_seed(0)
    net = build_model(config)
    model = (MoCA3DCube(net, PAPER.cube) if cube else net).to(device).train()
    mult = {"moca.": 0.02} if cube else {"transformer_decoder": 1.5, "box_embedding": 2.0}
    groups = param_groups(model, 1e-4, 2e-3, mult, [])
    opt = torch.optim.AdamW([{k: v for k, v in g.items() if k != "names"} for g in groups], lr=1e-4)
    criterion = build_criterion(model, PAPER.loss, PAPER.cube_loss)
    b = batch(n, config.feature_channels, device)

    def step():
        out = model(*model_inputs(model, b))
        criterion(out, b, 10, 120)["total"].backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
    return timed(step, steps, device)


def eval_case(n: int):
    gt = boxes(n, seed=1)
    pred = boxes(n, seed=2)
    W, H, f = 1242, 375, 721.5
    K = np.broadcast_to(np.array([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1.0]]), (n, 3, 3))
    lb = np.broadcast_to(np.array([512 / W, 0.0, 178.0, 0.0]), (n, 4))
    gt_uv, gt_z = project_letterboxed(gt, K, lb)
    uv, z = project_letterboxed(pred, K, lb)
    args = (gt_uv, gt_z, K, lb, gt)
    t = time.process_time()
    instance_metrics(uv, z, *args)
    rectified = time.process_time() - t
    t = time.process_time()
    instance_metrics(uv, z, *args, pred_box_cam=pred)
    return rectified / n, (time.process_time() - t) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="auto")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--eval-instances", type=int, default=2000)
    a = ap.parse_args()
    device = resolve_device(a.device)
    n = a.batch

    table = Table(title=f"MoCA3D-Cube on {device} (batch {n}, torch threads {torch.get_num_threads()})")
    for col in ("case", "wall ms/step", "CPU ms/step", "wall samples/s"):
        table.add_column(col, justify="right" if col != "case" else "left")

    def row(name, wall, cpu):
        table.add_row(name, f"{wall * 1e3:.1f}", f"{cpu * 1e3:.1f}", f"{n / wall:.1f}")

    row("(a) adapter + Cube loss, fwd+bwd (d 384)", *adapter_case(n, a.steps, device))
    for name, cfg in (("paper", load_recipe("omni3d_paper").model), ("demo", load_recipe("demo").model)):
        row(f"(b) {name}: MoCA3D step, its own loss", *train_step(cfg, False, n, a.steps, device))
        row(f"(b) {name}: MoCA3D-Cube joint step", *train_step(cfg, True, n, a.steps, device))
    print_table(table)

    rect, box = eval_case(a.eval_instances)
    t2 = Table(title=f"(c) eval scoring, {a.eval_instances} instances (CPU µs per instance)")
    t2.add_column("corners, rectified", justify="right")
    t2.add_column("parametric box", justify="right")
    t2.add_row(f"{rect * 1e6:.0f}", f"{box * 1e6:.0f}")
    print_table(t2)


if __name__ == "__main__":
    main()
