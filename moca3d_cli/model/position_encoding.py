"""DETR-style sine positional encodings: one for the image grid, one inside the box tokens."""

from __future__ import annotations

import torch
from torch import nn


def sine_frequencies(num_feats: int, temperature: float, device=None) -> torch.Tensor:
    """dim_t[k] = T^(2·floor(k/2)/num_feats): each frequency serves one sin and one cos channel."""
    k = torch.arange(num_feats, dtype=torch.float32, device=device)
    return temperature ** (2 * (k // 2) / num_feats)


def sine_encode(values: torch.Tensor, dim_t: torch.Tensor) -> torch.Tensor:
    """(…,) -> (…, len(dim_t)), channels interleaved sin(v/dim_t[2m]), cos(v/dim_t[2m+1])."""
    phase = values[..., None] / dim_t
    return torch.stack((phase[..., 0::2].sin(), phase[..., 1::2].cos()), dim=-1).flatten(-2)


class PositionEmbeddingSine(nn.Module):
    """Image-grid encoding, as the reference calls DETR's: mask None, positions 1..H and 1..W
    (cumulative sums of ones, not normalised, no 2π), channels [pos_y, pos_x]."""

    def __init__(self, num_pos_feats: int, temperature: float):
        super().__init__()
        self.num_pos_feats = num_pos_feats
        self.temperature = temperature
        # It depends on the grid shape alone, so it is computed once per (H, W, device).
        self._tokens: dict[tuple, torch.Tensor] = {}

    def tokens(self, H: int, W: int, device) -> torch.Tensor:
        """(1, H·W, 2·num_pos_feats) float32, row-major tokens (the batch-first transformer's layout)."""
        key = (H, W, str(device))
        if key not in self._tokens:
            with torch.inference_mode(False), torch.no_grad():  # a plain tensor, reusable by autograd later
                self._tokens[key] = self._encode(H, W, device)
        return self._tokens[key]

    def _encode(self, H: int, W: int, device) -> torch.Tensor:
        dim_t = sine_frequencies(self.num_pos_feats, self.temperature, device)
        y_embed = torch.arange(1, H + 1, dtype=torch.float32, device=device)[:, None].expand(H, W)
        x_embed = torch.arange(1, W + 1, dtype=torch.float32, device=device)[None, :].expand(H, W)
        pos = torch.cat((sine_encode(y_embed, dim_t), sine_encode(x_embed, dim_t)), dim=-1)
        return pos.reshape(1, H * W, -1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, C, H, W) -> (B, 2·num_pos_feats, H, W) in float32."""
        B, _, H, W = x.shape
        return self.tokens(H, W, x.device).view(1, H, W, -1).permute(0, 3, 1, 2).expand(B, -1, -1, -1)
