"""Soft-argmax over the heatmaps and bilinear sampling of each corner's depth map at its location.

Coordinates are heatmap indices (x = column 0..W−1, y = row), no +0.5 cell centre, as the
reference: index i is 512-frame pixel i·(512/W).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class SoftArgmax2D(nn.Module):
    def __init__(self, beta: float, mask_padding: bool = False):
        super().__init__()
        self.beta = beta
        self.mask_padding = mask_padding

    def forward(self, heatmaps: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
        """(B, K, H, W) heatmaps in [0, 1] -> (B, K, 2) expected (x, y) index.

        With `mask_padding` the probabilities are renormalised over the valid cells (`valid`
        (B, 1, H, W)); a sample with no valid cell keeps the plain softmax.
        """
        B, K, H, W = heatmaps.shape
        p = F.softmax(self.beta * heatmaps.float().flatten(2), dim=-1).view(B, K, H, W)
        if self.mask_padding and valid is not None:
            masked = p * valid.float()
            mass = masked.sum(dim=(2, 3), keepdim=True)
            p = torch.where(mass > 0, masked / mass.clamp(min=1e-12), p)
        ticks_x = torch.arange(W, dtype=p.dtype, device=p.device)
        ticks_y = torch.arange(H, dtype=p.dtype, device=p.device)
        x = (p.sum(dim=2) * ticks_x).sum(-1)
        y = (p.sum(dim=3) * ticks_y).sum(-1)
        return torch.stack([x, y], dim=-1)


def sample_depths(depth_maps: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """(B, K, H, W) maps, (B, K, 2) heatmap-index (x, y) -> (B, K): bilinear, align_corners=True."""
    B, K, H, W = depth_maps.shape
    scale = torch.tensor([W - 1, H - 1], dtype=coords.dtype, device=coords.device)
    grid = (2.0 * coords / scale - 1.0).reshape(B * K, 1, 1, 2)
    out = F.grid_sample(depth_maps.reshape(B * K, 1, H, W), grid.to(depth_maps.dtype),
                        mode="bilinear", align_corners=True)
    return out.view(B, K)
