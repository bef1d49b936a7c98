"""Dense prediction heads: per-corner heatmaps (sigmoid) and per-corner virtual-depth maps (softplus)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

HEATMAPS = "corner heatmaps"   # the reference's ModuleDict keys, spaces included (state-dict names)
DEPTHS = "corner depths"
NUM_CORNERS = 8


def _head(channels: int, final: nn.Module) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(channels, channels, 3, padding=1), nn.ReLU(),
                         nn.Conv2d(channels, NUM_CORNERS, 1), final)


class DenseHeads(nn.Module):
    """Conv3×3 → ReLU → Conv1×1 → activation. Conv biases start at 0, the heatmap's last at
    `heatmap_bias` (the recipe's model.heatmap_bias_init: −2.19 makes initial heatmaps ≈ 0.1, not 0.5).

    Both heads run as one: a 3×3 convolution with both heads' filters stacked (one pass over the
    128×128 input instead of two) and a grouped 1×1 convolution (each head reads its own half)."""

    def __init__(self, channels: int, heatmap_bias: float):
        super().__init__()
        self.heads_dict = nn.ModuleDict({HEATMAPS: _head(channels, nn.Sigmoid()),
                                         DEPTHS: _head(channels, nn.Softplus())})
        for head in self.heads_dict.values():
            for m in head.modules():
                if isinstance(m, nn.Conv2d):
                    nn.init.zeros_(m.bias)
        self.heads_dict[HEATMAPS][2].bias.data.fill_(heatmap_bias)

    def forward(self, x):
        """(B, C, H, W) -> {HEATMAPS, DEPTHS: (B, 8, H, W), contiguous}."""
        heads = list(self.heads_dict.values())
        hidden = F.relu_(F.conv2d(x, torch.cat([h[0].weight for h in heads]), torch.cat([h[0].bias for h in heads]),
                                  padding=1))
        out = F.conv2d(hidden, torch.cat([h[2].weight for h in heads]), torch.cat([h[2].bias for h in heads]),
                       groups=len(heads)).contiguous()
        return {role: head[3](part) for (role, head), part in zip(self.heads_dict.items(), out.split(NUM_CORNERS, 1),
                                                                  strict=True)}
