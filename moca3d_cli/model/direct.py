"""Direct-regression ablation: the fused 32×32 feature, RoI-Aligned on the 2D box, compressed and
fed to a 2-layer MLP that regresses the 8 corners and 8 depths (no heatmaps, no soft-argmax).

Corners are predicted relative to the box (centre + offset × size) so that the regression target
is box-invariant; depths as a sigmoid fraction of `max_depth` (the reference loss's clamp(d/100, 0, 1)).
"""

from __future__ import annotations

import torch
from torch import nn

from .heads import NUM_CORNERS
from .roi_align import roi_align


class DirectHead(nn.Module):
    def __init__(self, in_channels: int, roi_size: int, compress_channels: int, hidden: int, input_size: int,
                 max_depth: float):
        super().__init__()
        self.roi_size = roi_size
        self.input_size = input_size
        self.max_depth = max_depth
        self.compress = nn.Sequential(nn.Conv2d(in_channels, compress_channels, 1), nn.ReLU())
        self.mlp = nn.Sequential(nn.Linear(compress_channels * roi_size * roi_size, hidden), nn.ReLU(),
                                 nn.Linear(hidden, NUM_CORNERS * 3))

    def forward(self, fused: torch.Tensor, box_norm: torch.Tensor) -> dict[str, torch.Tensor]:
        B, _, H, W = fused.shape
        box_px = box_norm.float() * self.input_size
        rois = torch.cat([torch.arange(B, device=fused.device, dtype=torch.float32)[:, None], box_px], dim=1)
        pooled = roi_align(fused, rois, self.roi_size, spatial_scale=W / self.input_size,
                           sampling_ratio=2, aligned=True)
        raw = self.mlp(self.compress(pooled).flatten(1))
        offsets = raw[:, :2 * NUM_CORNERS].view(B, NUM_CORNERS, 2)
        x1, y1, x2, y2 = box_norm.unbind(-1)
        centre = torch.stack([(x1 + x2) / 2, (y1 + y2) / 2], dim=-1)[:, None]
        size = torch.stack([(x2 - x1), (y2 - y1)], dim=-1).clamp(min=1e-6)[:, None]
        corners_norm = centre + offsets * size
        depths = torch.sigmoid(raw[:, 2 * NUM_CORNERS:]) * self.max_depth
        return {"corners_px": corners_norm * self.input_size, "depths_virtual": depths}
