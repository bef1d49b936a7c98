"""The 9 box tokens: sine-encoded box keypoints through an MLP, plus a learned identity per keypoint."""

from __future__ import annotations

import math

import torch
from torch import nn

from .position_encoding import sine_encode, sine_frequencies

# (x, y) of each keypoint as indices into (x1, y1, x2, y2, xm, ym): TL, TR, BL, BR, top-mid,
# bottom-mid, left-mid, right-mid, centre.
KEYPOINTS = ((0, 1), (2, 1), (0, 3), (2, 3), (4, 1), (4, 3), (0, 5), (2, 5), (4, 5))
NUM_BOX_TOKENS = len(KEYPOINTS)


def box_keypoints(box_norm: torch.Tensor) -> torch.Tensor:
    """(B, 4) x1,y1,x2,y2 -> (B, 9, 2)."""
    x1, y1, x2, y2 = box_norm.unbind(-1)
    comps = torch.stack([x1, y1, x2, y2, (x1 + x2) / 2, (y1 + y2) / 2], dim=-1)
    idx = torch.tensor(KEYPOINTS, device=box_norm.device).flatten()
    return comps[:, idx].view(-1, NUM_BOX_TOKENS, 2)


class BoxEmbedding(nn.Module):
    """Unlike the image PE, coordinates in [0, 1] are scaled by 2π and channels are [x, y]."""

    def __init__(self, d_model: int, temperature: float):
        super().__init__()
        self.num_pos_feats = d_model // 2
        self.temperature = temperature
        self.mlp = nn.Sequential(nn.Linear(d_model, d_model), nn.ReLU(), nn.Linear(d_model, d_model))
        self.id_embed = nn.Embedding(NUM_BOX_TOKENS, d_model)

    def forward(self, box_norm: torch.Tensor) -> torch.Tensor:
        """(B, 4) -> (B, 9, d_model)."""
        dim_t = sine_frequencies(self.num_pos_feats, self.temperature, box_norm.device)
        pos = sine_encode(box_keypoints(box_norm.float()) * (2 * math.pi), dim_t).flatten(2)
        return self.mlp(pos) + self.id_embed.weight[None]
