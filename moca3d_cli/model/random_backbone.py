"""A random DINOv3 ViT written in the original hub `.pth` layout: the demo's `demo.backbone=random`, the
tests' and the benchmarks' backbone. It loads through `backbone.load_backbone` as a real checkpoint does.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch

from ..artifacts import atomic_path


def _randn(g: torch.Generator, *shape) -> torch.Tensor:
    return torch.randn(shape, generator=g)


def _matrix(g: torch.Generator, out_f: int, in_f: int) -> torch.Tensor:
    return _randn(g, out_f, in_f) / math.sqrt(in_f)


def _random_block(sd: dict, p: str, d: int, hidden: int, ffn: str, g: torch.Generator) -> None:
    """Block `p`'s tensors into `sd`, drawn from `g` in the order the fixture's recipe draws them."""
    sd[p + "norm1.weight"], sd[p + "norm1.bias"] = 1 + 0.2 * _randn(g, d), 0.1 * _randn(g, d)
    sd[p + "attn.qkv.weight"] = _matrix(g, 3 * d, d)
    bias = 0.1 * _randn(g, 3 * d)
    bias[d:2 * d] = 1 + _randn(g, d)
    sd[p + "attn.qkv.bias"] = bias
    sd[p + "attn.qkv.bias_mask"] = torch.cat([torch.ones(d), torch.zeros(d), torch.ones(d)])
    sd[p + "attn.proj.weight"], sd[p + "attn.proj.bias"] = _matrix(g, d, d), 0.1 * _randn(g, d)
    sd[p + "ls1.gamma"] = 0.2 + 0.8 * torch.rand(d, generator=g)
    sd[p + "norm2.weight"], sd[p + "norm2.bias"] = 1 + 0.2 * _randn(g, d), 0.1 * _randn(g, d)
    if ffn == "mlp":
        sd[p + "mlp.fc1.weight"], sd[p + "mlp.fc1.bias"] = _matrix(g, hidden, d), 0.1 * _randn(g, hidden)
        sd[p + "mlp.fc2.weight"], sd[p + "mlp.fc2.bias"] = _matrix(g, d, hidden), 0.1 * _randn(g, d)
    elif ffn == "swiglu":
        sd[p + "mlp.w1.weight"], sd[p + "mlp.w1.bias"] = _matrix(g, hidden, d), 0.1 * _randn(g, hidden)
        sd[p + "mlp.w2.weight"], sd[p + "mlp.w2.bias"] = _matrix(g, hidden, d), 0.1 * _randn(g, hidden)
        sd[p + "mlp.w3.weight"], sd[p + "mlp.w3.bias"] = _matrix(g, d, hidden), 0.1 * _randn(g, d)
    else:
        raise ValueError(f"ffn '{ffn}': use mlp or swiglu")
    sd[p + "ls2.gamma"] = 0.2 + 0.8 * torch.rand(d, generator=g)


def make_random_original_checkpoint(path: str | Path, embed_dim: int = 64, depth: int = 2, num_heads: int = 2,
                                    num_register_tokens: int = 4, patch_size: int = 16, ffn: str = "mlp",
                                    ffn_ratio: float = 4.0, rope_base: float = 100.0, seed: int = 0) -> Path:
    """Write a random DINOv3 ViT in the original hub `.pth` layout (packed qkv, bias_mask, RoPE periods).

    The values follow the reference fixture's recipe: layerscale U(0.2, 1), norm weights 1 + 0.2·N,
    biases 0.1·N, matrices N/sqrt(fan_in), tokens 0.5·N, and a large k bias that the mask must cancel.
    """
    if embed_dim % num_heads or (embed_dim // num_heads) % 4:
        raise ValueError(f"embed_dim {embed_dim} / num_heads {num_heads} must be a multiple of 4")
    g = torch.Generator().manual_seed(seed)
    d, head_dim = embed_dim, embed_dim // num_heads
    hidden = int(d * ffn_ratio)
    if ffn == "swiglu":
        hidden = (int(hidden * 2 / 3) + 7) // 8 * 8
    sd = {"cls_token": 0.5 * _randn(g, 1, 1, d)}
    if num_register_tokens:
        sd["storage_tokens"] = 0.5 * _randn(g, 1, num_register_tokens, d)
    sd["mask_token"] = 0.5 * _randn(g, 1, d)
    sd["patch_embed.proj.weight"] = _randn(g, d, 3, patch_size, patch_size) / math.sqrt(3 * patch_size ** 2)
    sd["patch_embed.proj.bias"] = 0.1 * _randn(g, d)
    n = head_dim // 4
    sd["rope_embed.periods"] = rope_base ** (torch.arange(n, dtype=torch.float32) / n)
    for i in range(depth):
        _random_block(sd, f"blocks.{i}.", d, hidden, ffn, g)
    sd["norm.weight"], sd["norm.bias"] = 1 + 0.2 * _randn(g, d), 0.1 * _randn(g, d)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(sd, tmp)
    return path
