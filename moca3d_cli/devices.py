"""Device choice: CUDA when available, else CPU; `--device` overrides."""

from __future__ import annotations

import torch

from .errors import MocaError


def resolve_device(name: str | None = None) -> torch.device:
    if name in (None, "", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise MocaError(f"--device '{name}': not a device (use cpu, cuda or cuda:N)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise MocaError(f"--device '{name}': CUDA is not available on this machine (use --device cpu)")
    return device
