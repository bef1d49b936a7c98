"""DINOv3 ViT in plain torch, for original `.pth` checkpoints: no `transformers` import (seconds of start-up).

The same computation as transformers' `DINOv3ViTModel` in eval mode (its state-dict names too, so
`dinov3_checkpoint.convert_original` feeds either): patch embedding, CLS + register tokens, pre-norm blocks
with 2D RoPE on the patch tokens' queries and keys, layerscale, MLP or SwiGLU, final LayerNorm.
The RoPE coordinate augmentation is a training-time device and is left out: the backbone is frozen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

_ACTIVATIONS = {"gelu": F.gelu, "silu": F.silu}


@dataclass(frozen=True)
class DINOv3Config:
    """The architecture, as `dinov3_checkpoint.original_config` reads it (transformers' field names)."""

    hidden_size: int
    num_hidden_layers: int
    num_attention_heads: int
    intermediate_size: int
    use_gated_mlp: bool
    hidden_act: str
    num_register_tokens: int
    patch_size: int
    num_channels: int
    rope_theta: float
    layer_norm_eps: float
    query_bias: bool
    key_bias: bool
    value_bias: bool
    proj_bias: bool
    mlp_bias: bool


class Output(NamedTuple):
    last_hidden_state: torch.Tensor     # (B, 1 + registers + patches, C) after the final LayerNorm


class Embeddings(nn.Module):
    def __init__(self, cfg: DINOv3Config):
        super().__init__()
        d = cfg.hidden_size
        self.cls_token = nn.Parameter(torch.empty(1, 1, d))
        self.mask_token = nn.Parameter(torch.empty(1, 1, d))     # pre-training only; kept for a strict load
        self.register_tokens = nn.Parameter(torch.empty(1, cfg.num_register_tokens, d))
        self.patch_embeddings = nn.Conv2d(cfg.num_channels, d, kernel_size=cfg.patch_size, stride=cfg.patch_size)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        b = pixels.shape[0]
        patches = self.patch_embeddings(pixels.to(self.patch_embeddings.weight.dtype)).flatten(2).transpose(1, 2)
        return torch.cat([self.cls_token.expand(b, -1, -1), self.register_tokens.expand(b, -1, -1), patches], dim=1)


def rope(cfg: DINOv3Config, grid_h: int, grid_w: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """cos, sin (h·w, head_dim) of the patch centres in [-1, 1], head_dim/4 periods base**(4i/head_dim) per axis."""
    head_dim = cfg.hidden_size // cfg.num_attention_heads
    inv_freq = 1 / cfg.rope_theta ** torch.arange(0, 1, 4 / head_dim, dtype=torch.float32, device=device)
    ys = torch.arange(0.5, grid_h, dtype=torch.float32, device=device) / grid_h
    xs = torch.arange(0.5, grid_w, dtype=torch.float32, device=device) / grid_w
    coords = 2.0 * torch.stack(torch.meshgrid(ys, xs, indexing="ij"), dim=-1).flatten(0, 1) - 1.0
    angles = (2 * math.pi * coords[:, :, None] * inv_freq[None, None, :]).flatten(1, 2).tile(2)
    return torch.cos(angles), torch.sin(angles)


def _rotate_half(x: torch.Tensor) -> torch.Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat((-x2, x1), dim=-1)


class Attention(nn.Module):
    def __init__(self, cfg: DINOv3Config):
        super().__init__()
        d, self.heads = cfg.hidden_size, cfg.num_attention_heads
        self.q_proj = nn.Linear(d, d, bias=cfg.query_bias)
        self.k_proj = nn.Linear(d, d, bias=cfg.key_bias)
        self.v_proj = nn.Linear(d, d, bias=cfg.value_bias)
        self.o_proj = nn.Linear(d, d, bias=cfg.proj_bias)

    def forward(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        q, k, v = (p(x).view(b, n, self.heads, d // self.heads).transpose(1, 2)
                   for p in (self.q_proj, self.k_proj, self.v_proj))
        prefix = n - cos.shape[0]        # CLS and registers carry no position
        q, k = (torch.cat((t[..., :prefix, :], t[..., prefix:, :] * cos + _rotate_half(t[..., prefix:, :]) * sin),
                          dim=-2) for t in (q, k))
        out = F.scaled_dot_product_attention(q, k, v)
        return self.o_proj(out.transpose(1, 2).reshape(b, n, d))


class LayerScale(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.lambda1 = nn.Parameter(torch.empty(d))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.lambda1


class MLP(nn.Module):
    def __init__(self, cfg: DINOv3Config):
        super().__init__()
        d, hidden, bias = cfg.hidden_size, cfg.intermediate_size, cfg.mlp_bias
        self.gated = cfg.use_gated_mlp
        if self.gated:
            self.gate_proj = nn.Linear(d, hidden, bias=bias)
        self.up_proj = nn.Linear(d, hidden, bias=bias)
        self.down_proj = nn.Linear(hidden, d, bias=bias)
        self.act = _ACTIVATIONS[cfg.hidden_act]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.gated:
            return self.down_proj(self.act(self.gate_proj(x)) * self.up_proj(x))
        return self.down_proj(self.act(self.up_proj(x)))


class Layer(nn.Module):
    def __init__(self, cfg: DINOv3Config):
        super().__init__()
        d, eps = cfg.hidden_size, cfg.layer_norm_eps
        self.norm1, self.attention, self.layer_scale1 = nn.LayerNorm(d, eps=eps), Attention(cfg), LayerScale(d)
        self.norm2, self.mlp, self.layer_scale2 = nn.LayerNorm(d, eps=eps), MLP(cfg), LayerScale(d)

    def forward(self, x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
        x = x + self.layer_scale1(self.attention(self.norm1(x), cos, sin))
        return x + self.layer_scale2(self.mlp(self.norm2(x)))


class Encoder(nn.Module):
    def __init__(self, cfg: DINOv3Config):
        super().__init__()
        self.layer = nn.ModuleList(Layer(cfg) for _ in range(cfg.num_hidden_layers))


class DINOv3ViT(nn.Module):
    """Attribute names as transformers' DINOv3ViTModel (`embeddings.`, `model.layer.N.`, `norm.`)."""

    def __init__(self, config: DINOv3Config):
        super().__init__()
        self.config = config
        self.embeddings = Embeddings(config)
        self.model = Encoder(config)
        self.norm = nn.LayerNorm(config.hidden_size, eps=config.layer_norm_eps)

    def forward(self, pixel_values: torch.Tensor) -> Output:
        p = self.config.patch_size
        pixel_values = pixel_values.to(self.embeddings.patch_embeddings.weight.dtype)
        x = self.embeddings(pixel_values)
        cos, sin = rope(self.config, pixel_values.shape[2] // p, pixel_values.shape[3] // p, pixel_values.device)
        cos, sin = cos.to(pixel_values.dtype), sin.to(pixel_values.dtype)
        for layer in self.model.layer:
            x = layer(x, cos, sin)
        return Output(self.norm(x))
