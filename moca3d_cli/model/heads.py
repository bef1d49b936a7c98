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
    128×128 input instead of two) and a grouped 1×1 convolution (each head reads its own half).
    Inference that needs each corner's depth only where it is sampled runs `heatmaps` and `depths_at`."""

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

    def heatmaps(self, x: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) -> the heatmap head's (B, 8, H, W) alone."""
        conv1, _, conv2, final = self.heads_dict[HEATMAPS]
        return final(conv2(F.relu_(conv1(x))))

    def depths_at(self, x: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        """`soft_argmax.sample_depths(self(x)[DEPTHS], coords)` for (B, C, H, W) `x` and (B, 8, 2) heatmap-index
        (x, y) `coords`: the depth head evaluated at the 4 cells around each corner only, not on the whole map
        (bilinear with align_corners=True, cells outside the map count 0, as grid_sample's zero padding)."""
        conv1, _, conv2, final = self.heads_dict[DEPTHS]
        B, C, H, W = x.shape
        corner = coords.floor()
        frac = coords - corner
        step = torch.tensor([[0, 0], [1, 0], [0, 1], [1, 1]], device=x.device)        # (x, y) to the 4 cells
        cells = corner.long()[:, :, None, :] + step                                     # (B, 8, 4, 2)
        weight = torch.where(step.bool(), frac[:, :, None, :], 1.0 - frac[:, :, None, :]).prod(-1)
        weight = weight * ((cells >= 0).all(-1) & (cells[..., 0] < W) & (cells[..., 1] < H))
        # each cell's 3×3 neighbourhood (zero padding, as the convolution's)
        tap = torch.arange(-1, 2, device=x.device)
        cols = cells[..., 0, None, None] + tap                                           # (B, 8, 4, 1, 3)
        rows = cells[..., 1, None, None] + tap[:, None]                                  # (B, 8, 4, 3, 1)
        inside = ((rows >= 0) & (rows < H) & (cols >= 0) & (cols < W)).flatten(-2)       # (B, 8, 4, 9)
        image = torch.arange(B, device=x.device).view(B, 1, 1, 1, 1)
        hwc = x.permute(0, 2, 3, 1)
        patches = hwc[image, rows.clamp(0, H - 1), cols.clamp(0, W - 1)].flatten(-3, -2) * inside[..., None]
        kernel = conv1.weight.permute(2, 3, 1, 0).reshape(9 * C, -1)                    # (dy, dx, c_in) x c_out
        hidden = F.relu_(torch.addmm(conv1.bias, patches.reshape(-1, 9 * C), kernel)).view(B, NUM_CORNERS, 4, -1)
        depth = final((hidden * conv2.weight[None, :, None, :, 0, 0]).sum(-1) + conv2.bias[None, :, None])
        return (depth * weight).sum(-1)
