"""The network over a batch of cached features, as validation, eval and the benchmarks run it: the inputs
the model declares (`INPUTS`), then the post-processor (model/postprocess.py)."""

from __future__ import annotations

import numpy as np
import torch

from .model import unwrap
from .model.postprocess import postprocess


def model_inputs(model: torch.nn.Module, batch: dict) -> list[torch.Tensor]:
    """The network's positional inputs from a batch, by the keys the (unwrapped) model declares."""
    return [batch[key] for key in unwrap(model).INPUTS]


def run_batch(model: torch.nn.Module, batch: dict, device: torch.device,
              cuboids: bool = False) -> dict[str, np.ndarray]:
    """The model on one batch of dataset items (data/dataset.py `FeatureSamples`, un-augmented) -> `postprocess`'s
    arrays (`corners_letterbox_px`, `depths_m`, ... and for MoCA3D-Cube `cube_corners_m`, ...); `cuboids`: also
    the rectified cuboids predict reports."""
    out = model(*[t.to(device, non_blocking=True) for t in model_inputs(model, batch)])
    return postprocess(out, batch["letterbox"], batch["height_px"], batch["K"], cuboids)
