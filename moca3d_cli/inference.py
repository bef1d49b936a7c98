"""The one way to run the network over a batch of cached features, as validation, eval, predict and the
benchmarks do: the inputs the model declares (`INPUTS`), and outputs in the units the metrics take."""

from __future__ import annotations

import numpy as np
import torch

from .geometry import virtual_to_depth
from .model import unwrap


def model_inputs(model: torch.nn.Module, batch: dict) -> list[torch.Tensor]:
    """The network's positional inputs from a batch, by the keys the (unwrapped) model declares."""
    return [batch[key] for key in unwrap(model).INPUTS]


def run_batch(model: torch.nn.Module, batch: dict, device: torch.device) -> dict[str, np.ndarray]:
    """The model on one batch of dataset items (data/dataset.py `FeatureSamples`, un-augmented) ->
    float64 `corners_px512` (B, 8, 2) in letterbox pixels, `depth_m` (B, 8) metres and, for MoCA3D-Cube,
    `box_cam_m` (B, 8, 3): its parametric box in the camera frame."""
    out = model(*[t.to(device, non_blocking=True) for t in model_inputs(model, batch)])
    depth_virtual = out["depths_virtual"].double().cpu().numpy()
    result = {"corners_px512": out["corners_px"].double().cpu().numpy(),
              "depth_m": virtual_to_depth(depth_virtual, batch["height_px"].numpy(), batch["K"][:, 1, 1].numpy())}
    if "cube_corners_m" in out:
        result["box_cam_m"] = out["cube_corners_m"].double().cpu().numpy()
    return result
