"""`MoCA3DConfig`: the recipe's `model:` section. Defaults are the paper's / released model's."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from ..errors import MocaError


@dataclass
class MoCA3DConfig:
    # `heatmap` is MoCA3D; `direct` is the regression ablation (RoI-Align + MLP on the fused feature).
    head: Literal["heatmap", "direct"] = "heatmap"

    # sizes
    feature_channels: int = 1024      # DINOv3 ViT-L/16 hidden size
    d_model: int = 384
    nhead: int = 6
    encoder_layers: int = 4
    decoder_layers: int = 4
    dim_feedforward: int = 1024
    dropout: float = 0.15
    activation: Literal["relu", "gelu"] = "relu"
    input_size: int = 512             # letterbox side, pixels
    patch_size: int = 16              # backbone patch: input_size / patch_size = feature grid (32)
    heatmap_size: int = 128           # grid × 2^k, one ×2 upsampling stage per factor 2

    # positional encodings (reference: image PE un-normalised [y, x]; box PE ×2π [x, y])
    pe_temperature: float = 10000.0
    box_pe_temperature: float = 10000.0

    # box prior map with a learned sigmoid gate
    use_box_prior: bool = True
    box_prior_init_logit: float = -3.0
    box_prior_clamp: float = 4.0
    box_prior_dropout: float = 0.1

    # token masking (training only)
    token_mask_prob: float = 0.25
    mask_block_prob: float = 0.4
    block_mask_hw: int = 4
    exclude_masked_token_attn: bool = True
    mask_scale_by_keep_ratio: bool = False
    # The reference draws prior dropout and block-vs-random masking once per batch; true draws per sample.
    augment_per_sample: bool = False

    # heads and soft-argmax
    heatmap_bias_init: float = -2.19   # sigmoid ≈ 0.10 at init
    soft_argmax_beta: float = 100.0
    # The reference gives padded heatmap cells softmax weight exp(0); true renormalises over valid cells.
    soft_argmax_mask_padding: bool = False

    # direct-regression head (head: direct)
    direct_roi_size: int = 7
    direct_compress_channels: int = 64
    direct_hidden: int = 512
    direct_max_depth: float = 100.0    # virtual depth that a normalised output of 1 means

    @property
    def feature_grid(self) -> int:
        return self.input_size // self.patch_size

    @property
    def upsample_stages(self) -> int:
        return int(round(math.log2(self.heatmap_size / self.feature_grid)))

    def validate(self, source: str = "model") -> "MoCA3DConfig":
        """Raise a MocaError naming the first inconsistent key."""
        if self.d_model % self.nhead:
            raise MocaError(f"{source}: d_model {self.d_model} is not divisible by nhead {self.nhead}")
        if self.d_model % 2:
            raise MocaError(f"{source}: d_model must be even (sine encodings split it in halves), got {self.d_model}")
        if self.input_size % self.patch_size:
            raise MocaError(f"{source}: input_size {self.input_size} is not a multiple of patch_size {self.patch_size}")
        grid = self.feature_grid
        stages = self.heatmap_size / grid
        if stages < 2 or 2 ** self.upsample_stages != stages:
            raise MocaError(f"{source}: heatmap_size {self.heatmap_size} must be the feature grid {grid} "
                            f"times a power of two ≥ 2 (e.g. {grid * 4})")
        if self.d_model % (2 ** self.upsample_stages):
            raise MocaError(f"{source}: d_model {self.d_model} must be divisible by {2 ** self.upsample_stages} "
                            f"(each upsampling stage halves the channels)")
        for key in ("feature_channels", "encoder_layers", "decoder_layers", "dim_feedforward", "direct_roi_size",
                    "direct_compress_channels", "direct_hidden"):
            if getattr(self, key) < 1:
                raise MocaError(f"{source}: {key} must be ≥ 1, got {getattr(self, key)}")
        for key in ("dropout", "box_prior_dropout", "token_mask_prob", "mask_block_prob"):
            if not 0.0 <= getattr(self, key) <= 1.0:
                raise MocaError(f"{source}: {key} must be in [0, 1], got {getattr(self, key)}")
        return self
