"""Optimisation pieces of the training loop: parameter groups, LR schedule, EMA, AMP, RNG state.

Parameter groups reproduce the reference's table (docs/train.md); the schedule is the reference's
warm-up + cosine, but stepped once per *optimizer* step with the number of optimizer steps per epoch
(the reference counts micro-batches and so runs at half speed with accumulation 2, docs/differences.md).
"""

from __future__ import annotations

import copy
import math
import random
from contextlib import nullcontext
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


def param_groups(model: nn.Module, lr: float, weight_decay: float, lr_multipliers: dict[str, float],
                 no_decay: list[str]) -> list[dict]:
    """AdamW groups, one per (lr multiplier, decayed?), in order of first appearance.

    No decay for 1-D tensors, `.bias`, and names containing a `no_decay` entry; a 0-dim tensor
    (the box-prior gate) *is* decayed, as in the reference. The multiplier is the first entry of
    `lr_multipliers` whose key is a substring of the name, else 1.
    """
    groups: dict[tuple[float, bool], dict] = {}
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        decay = not (p.ndim == 1 or name.endswith(".bias") or any(k in name for k in no_decay))
        scale = next((float(m) for k, m in lr_multipliers.items() if k in name), 1.0)
        g = groups.setdefault((scale, decay), {"params": [], "names": [], "lr_scale": scale,
                                               "lr": lr * scale, "weight_decay": weight_decay if decay else 0.0})
        g["params"].append(p)
        g["names"].append(name)
    return list(groups.values())


class WarmupCosine:
    """LR factor at optimizer step s: linear warm-up from 0 over `warmup_epochs`, then cosine to 0.

    A class (not a lambda) so LambdaLR can save it in its state dict.
    """

    def __init__(self, steps_per_epoch: int, warmup_epochs: float, epochs: float):
        self.steps_per_epoch, self.warmup_epochs, self.epochs = steps_per_epoch, warmup_epochs, epochs

    def __call__(self, step: int) -> float:
        e = step / self.steps_per_epoch
        if e < self.warmup_epochs:
            return e / self.warmup_epochs
        span = max(self.epochs - self.warmup_epochs, 1e-12)
        return 0.5 * (1.0 + math.cos(math.pi * min((e - self.warmup_epochs) / span, 1.0)))


def build_scheduler(optimizer: torch.optim.Optimizer, steps_per_epoch: int, warmup_epochs: float,
                    epochs: float) -> torch.optim.lr_scheduler.LambdaLR:
    return torch.optim.lr_scheduler.LambdaLR(optimizer, WarmupCosine(steps_per_epoch, warmup_epochs, epochs))


class ModelEma:
    """Exponential moving average of a model's whole state dict (BatchNorm buffers included).

    Float entries: ema ← decay·ema + (1 − decay)·model after every optimizer step; integer buffers
    (`num_batches_tracked`) are copied.
    """

    def __init__(self, model: nn.Module, decay: float):
        self.decay = decay
        self.module = copy.deepcopy(model).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        current = model.state_dict()
        for name, ema_v in self.module.state_dict().items():
            v = current[name].detach()
            if ema_v.dtype.is_floating_point:
                ema_v.mul_(self.decay).add_(v.to(ema_v.dtype), alpha=1.0 - self.decay)
            else:
                ema_v.copy_(v)

    def state_dict(self) -> dict:
        return self.module.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.module.load_state_dict(state)


@dataclass
class Amp:
    """Autocast dtype (None = fp32) and whether a GradScaler is needed."""

    dtype: torch.dtype | None
    device_type: str

    @property
    def name(self) -> str:
        return {None: "fp32", torch.bfloat16: "bf16", torch.float16: "fp16"}[self.dtype]

    @property
    def needs_scaler(self) -> bool:
        return self.dtype == torch.float16

    def autocast(self):
        if self.dtype is None:
            return nullcontext()
        return torch.autocast(self.device_type, dtype=self.dtype)

    def scaler(self) -> torch.amp.GradScaler:
        return torch.amp.GradScaler(self.device_type, enabled=self.needs_scaler)


def resolve_amp(mode: str, device: torch.device) -> Amp:
    """auto: bf16 on CUDA where supported, else fp16 (with a scaler); fp32 on CPU, where fp16 asked for
    runs in fp32 too (devices.cpu_half_to_fp32)."""
    from ...devices import cpu_half_to_fp32

    if cpu_half_to_fp32(mode, device.type, "train.amp"):
        mode = "off"
    if mode == "auto":
        if device.type == "cuda":
            mode = "bf16" if torch.cuda.is_bf16_supported() else "fp16"
        else:
            mode = "off"
    dtype = {"off": None, "bf16": torch.bfloat16, "fp16": torch.float16}[mode]
    return Amp(dtype, device.type)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    torch.manual_seed(seed)


def rng_state() -> dict:
    """Every RNG's state as tensors, numbers and strings only, so the resume state that holds it loads
    with `torch.load(weights_only=True)` (numpy's arrays and Python's tuples are stored as tensors)."""
    version, mt, gauss_next = random.getstate()
    np_state = np.random.get_state(legacy=False)
    state = {"python": {"version": version, "state": torch.tensor(mt, dtype=torch.int64), "gauss_next": gauss_next},
             "numpy": {"bit_generator": np_state["bit_generator"],
                       "key": torch.from_numpy(np_state["state"]["key"].astype(np.int64)),
                       "pos": int(np_state["state"]["pos"]), "has_gauss": int(np_state["has_gauss"]),
                       "gauss": float(np_state["gauss"])},
             "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    py, nps = state["python"], state["numpy"]
    random.setstate((py["version"], tuple(py["state"].tolist()), py["gauss_next"]))
    np.random.set_state({"bit_generator": nps["bit_generator"],
                         "state": {"key": nps["key"].numpy().astype(np.uint32), "pos": nps["pos"]},
                         "has_gauss": nps["has_gauss"], "gauss": nps["gauss"]})
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
