"""A trainable tiny DINOv3 ViT with a linear dense readout, and its export to the original `.pth` layout.

The network is transformers' DINOv3ViTModel itself (what `backbone.load_backbone` builds), so the
features it is trained on are the ones MoCA3D later reads: last block, final LayerNorm, patch tokens.
`to_original_state_dict` writes the facebookresearch/dinov3 keys (packed qkv with the zero k-bias
mask, RoPE periods, layerscale gammas), which `load_backbone` reads back strictly.
"""

from __future__ import annotations

import torch
from torch import nn

LAYER_NORM_EPS = 1e-5


def vit_config(embed_dim: int, depth: int, num_heads: int, patch_size: int, num_register_tokens: int = 4,
               ffn_ratio: float = 4.0, rope_base: float = 100.0):
    """DINOv3ViTConfig of a ViT as the released DINOv3 ones are built (no k bias, layerscale, MLP ffn)."""
    from transformers import DINOv3ViTConfig

    return DINOv3ViTConfig(
        hidden_size=embed_dim, num_hidden_layers=depth, num_attention_heads=num_heads,
        intermediate_size=int(embed_dim * ffn_ratio), use_gated_mlp=False, hidden_act="gelu",
        num_register_tokens=num_register_tokens, patch_size=patch_size, num_channels=3, rope_theta=rope_base,
        layer_norm_eps=LAYER_NORM_EPS, query_bias=True, key_bias=False, value_bias=True, proj_bias=True,
        mlp_bias=True, layerscale_value=1.0, drop_path_rate=0.0)


class DenseReadout(nn.Module):
    """Patch tokens (B, C, h, w) -> (B, channels, h·up, w·up): one linear map per token, pixel-shuffled."""

    def __init__(self, embed_dim: int, channels: int, up: int):
        super().__init__()
        self.proj = nn.Conv2d(embed_dim, channels * up * up, kernel_size=1)
        self.shuffle = nn.PixelShuffle(up)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.shuffle(self.proj(tokens))


class PretrainNet(nn.Module):
    """ViT + readout. The ViT stays in eval mode (no RoPE coordinate augmentation, as when frozen)."""

    def __init__(self, config, channels: int, up: int):
        super().__init__()
        from transformers.models.dinov3_vit.modeling_dinov3_vit import DINOv3ViTModel

        self.vit = DINOv3ViTModel(config)
        self.readout = DenseReadout(config.hidden_size, channels, up)
        self.prefix = 1 + config.num_register_tokens

    def features(self, pixels: torch.Tensor) -> torch.Tensor:
        b, _, h, w = pixels.shape
        p = self.vit.config.patch_size
        tokens = self.vit(pixel_values=pixels).last_hidden_state[:, self.prefix:]
        return tokens.transpose(1, 2).reshape(b, -1, h // p, w // p)

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        return self.readout(self.features(pixels))

    def train(self, mode: bool = True):
        super().train(mode)
        self.vit.train(False)
        return self


def to_original_state_dict(vit, dtype: torch.dtype = torch.float32) -> dict[str, torch.Tensor]:
    """transformers DINOv3ViTModel -> the original hub layout (`dinov3_checkpoint.convert_original`'s inverse)."""
    cfg = vit.config
    sd = {k: v.detach().cpu() for k, v in vit.state_dict().items()}
    d = cfg.hidden_size
    n = cfg.hidden_size // cfg.num_attention_heads // 4
    out = {"cls_token": sd["embeddings.cls_token"], "mask_token": sd["embeddings.mask_token"].reshape(1, d),
           "patch_embed.proj.weight": sd["embeddings.patch_embeddings.weight"],
           "patch_embed.proj.bias": sd["embeddings.patch_embeddings.bias"],
           "norm.weight": sd["norm.weight"], "norm.bias": sd["norm.bias"]}
    if cfg.num_register_tokens:
        out["storage_tokens"] = sd["embeddings.register_tokens"]
    for i in range(cfg.num_hidden_layers):
        h, o = f"model.layer.{i}.", f"blocks.{i}."
        for name in ("norm1", "norm2"):
            out[o + name + ".weight"], out[o + name + ".bias"] = sd[h + name + ".weight"], sd[h + name + ".bias"]
        out[o + "attn.qkv.weight"] = torch.cat([sd[f"{h}attention.{x}_proj.weight"] for x in "qkv"])
        # The released checkpoints store a k bias that a mask zeroes; transformers has none.
        out[o + "attn.qkv.bias"] = torch.cat([sd[h + "attention.q_proj.bias"], torch.zeros(d),
                                              sd[h + "attention.v_proj.bias"]])
        out[o + "attn.qkv.bias_mask"] = torch.cat([torch.ones(d), torch.zeros(d), torch.ones(d)])
        out[o + "attn.proj.weight"], out[o + "attn.proj.bias"] = (sd[h + "attention.o_proj.weight"],
                                                                  sd[h + "attention.o_proj.bias"])
        out[o + "ls1.gamma"], out[o + "ls2.gamma"] = sd[h + "layer_scale1.lambda1"], sd[h + "layer_scale2.lambda1"]
        for orig, hf in (("fc1", "up_proj"), ("fc2", "down_proj")):
            out[f"{o}mlp.{orig}.weight"] = sd[f"{h}mlp.{hf}.weight"]
            out[f"{o}mlp.{orig}.bias"] = sd[f"{h}mlp.{hf}.bias"]
    out = {k: v.to(dtype).contiguous() for k, v in out.items()}
    # The periods are read back exactly (base**(i/n) to 1e-4), so they stay float32 in any dtype.
    out["rope_embed.periods"] = cfg.rope_theta ** (torch.arange(n, dtype=torch.float32) / n)
    return out
