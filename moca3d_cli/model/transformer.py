"""Pre-norm transformer: an encoder over the image tokens and a decoder whose image tokens
attend to the 9 box tokens. Sequence-first (N, B, C), as DETR and the reference."""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

_ACTIVATIONS = {"relu": F.relu, "gelu": F.gelu}


def patch_padding_mask(padding_mask: torch.Tensor, grid_hw: tuple[int, int]) -> torch.Tensor:
    """(B, S, S) bool pixels -> (B, H·W) bool tokens: a token is padding iff its whole patch is."""
    H, W = grid_hw
    S_h, S_w = padding_mask.shape[-2:]
    kernel = (S_h // H, S_w // W)
    ratio = F.avg_pool2d(padding_mask[:, None].float(), kernel_size=kernel, stride=kernel, ceil_mode=True)
    return (ratio == 1.0).flatten(1)


def guard_key_padding(key_padding_mask: torch.Tensor) -> torch.Tensor:
    """A sample whose every key is masked would get a NaN softmax; it attends to all keys instead."""
    return key_padding_mask & ~key_padding_mask.all(dim=1, keepdim=True)


def _attend(attn: nn.MultiheadAttention, q, k, v, key_padding_mask=None):
    # need_weights=False takes PyTorch's scaled_dot_product_attention path: same math as the
    # reference's explicit softmax, without materialising averaged weights.
    return attn(q, k, v, key_padding_mask=key_padding_mask, need_weights=False)[0]


class TransformerEncoderLayer(nn.Module):
    def __init__(self, d_model: int, nhead: int, dim_feedforward: int, dropout: float, activation: str):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, nhead, dropout=dropout)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.activation = _ACTIVATIONS[activation]

    def forward(self, x, key_padding_mask=None, pos=None):
        h = self.norm1(x)
        qk = h + pos
        x = x + self.dropout1(_attend(self.self_attn, qk, qk, h, key_padding_mask))
        h = self.linear2(self.dropout(self.activation(self.linear1(self.norm2(x)))))
        return x + self.dropout2(h)


class TransformerDecoderLayer(nn.Module):
    """Self-attention over image tokens (masked like the encoder), then cross-attention from the
    image tokens (with PE) to the box tokens (no PE, no mask); the box tokens are not updated."""

    def __init__(self, d_model: int, nhead: int, dim_feedforward: int, dropout: float, activation: str):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, nhead, dropout=dropout)
        self.cross_attn = nn.MultiheadAttention(d_model, nhead, dropout=dropout)
        self.linear1 = nn.Linear(d_model, dim_feedforward)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(dim_feedforward, d_model)
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)
        self.norm3 = nn.LayerNorm(d_model)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)
        self.dropout3 = nn.Dropout(dropout)
        self.activation = _ACTIVATIONS[activation]

    def forward(self, x, box_tokens, key_padding_mask=None, pos=None):
        h = self.norm1(x)
        qk = h + pos
        x = x + self.dropout1(_attend(self.self_attn, qk, qk, h, key_padding_mask))
        x = x + self.dropout2(_attend(self.cross_attn, self.norm2(x) + pos, box_tokens, box_tokens))
        h = self.linear2(self.dropout(self.activation(self.linear1(self.norm3(x)))))
        return x + self.dropout3(h)


class TransformerEncoder(nn.Module):
    """No final norm. Layers are deep copies of one, so they start from identical weights (DETR)."""

    def __init__(self, layer: TransformerEncoderLayer, num_layers: int):
        super().__init__()
        self.layers = nn.ModuleList(copy.deepcopy(layer) for _ in range(num_layers))

    def forward(self, x, key_padding_mask=None, pos=None):
        for layer in self.layers:
            x = layer(x, key_padding_mask=key_padding_mask, pos=pos)
        return x


class TransformerDecoder(nn.Module):
    def __init__(self, layer: TransformerDecoderLayer, num_layers: int):
        super().__init__()
        self.layers = nn.ModuleList(copy.deepcopy(layer) for _ in range(num_layers))

    def forward(self, x, box_tokens, key_padding_mask=None, pos=None):
        for layer in self.layers:
            x = layer(x, box_tokens, key_padding_mask=key_padding_mask, pos=pos)
        return x
