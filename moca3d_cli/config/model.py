"""The network's sections: `model:` (`MoCA3DConfig`; its values live in the recipes only, the paper's
and the released model's in `pipelines/omni3d_paper.yaml`, and `paper_config()` reads them) and
`cube:` (the MoCA3D-Cube adapter)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Literal

from ..errors import MocaError
from ..ranges import check_ranges
from ..recipe_loader import load_sections

PAPER_RECIPE = "omni3d_paper"


@dataclass
class MoCA3DConfig:
    """The recipe's `model:` section."""

    # `heatmap` is MoCA3D; `direct` is the regression ablation (RoI-Align + MLP on the fused feature).
    head: Literal["heatmap", "direct"]

    # sizes
    feature_channels: int  # the backbone's hidden size
    d_model: int
    nhead: int
    encoder_layers: int
    decoder_layers: int
    dim_feedforward: int
    dropout: float
    activation: Literal["relu", "gelu"]
    input_size: int  # letterbox side, pixels: also prepare's and cache-features' frame (512 in the paper)
    patch_size: int  # backbone patch: input_size / patch_size = feature grid (32)
    heatmap_size: int  # grid × 2^k, one ×2 upsampling stage per factor 2

    # positional encodings (reference: image PE un-normalised [y, x]; box PE ×2π [x, y])
    pe_temperature: float
    box_pe_temperature: float

    # box prior map with a learned sigmoid gate
    use_box_prior: bool
    box_prior_init_logit: float
    box_prior_clamp: float
    box_prior_dropout: float

    # token masking (training only)
    token_mask_prob: float
    mask_block_prob: float
    block_mask_hw: int
    exclude_masked_token_attn: bool
    mask_scale_by_keep_ratio: bool
    # The reference draws prior dropout and block-vs-random masking once per batch; true draws per sample.
    augment_per_sample: bool

    # heads and soft-argmax
    heatmap_bias_init: float  # the heatmap logits' initial bias
    soft_argmax_beta: float
    # The reference gives padded heatmap cells softmax weight exp(0); true renormalises over valid cells.
    soft_argmax_mask_padding: bool

    # direct-regression head (head: direct)
    direct_roi_size: int
    direct_compress_channels: int
    direct_hidden: int
    direct_max_depth: float  # virtual depth that a normalised output of 1 means

    @property
    def feature_grid(self) -> int:
        return self.input_size // self.patch_size

    @property
    def upsample_stages(self) -> int:
        return int(round(math.log2(self.heatmap_size / self.feature_grid)))

    def validate(self, source: str = "model") -> "MoCA3DConfig":
        """Raise a MocaError naming the first key out of its range (ranges.py) or inconsistent with another."""
        check_ranges(self, "model", source)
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
        return self


def paper_config(**changes) -> MoCA3DConfig:
    """The paper's network (the recipe's `model:` section), with `changes` on top; what a checkpoint
    without our metadata (the reference's) is read with beyond what its tensor shapes tell."""
    cfg = load_sections(PAPER_RECIPE, None, {"model": MoCA3DConfig})["model"]
    return dataclasses.replace(cfg, **changes)


@dataclass
class CubeConfig:
    """The recipe's `cube:` section (the reference's MoCA_cube_config values)."""

    roi_size: int
    roi_sampling_ratio: int
    roi_channels: int
    hidden: int
    dropout: float
    roi_erase_prob: float   # training only: one rectangle of the RoI zeroed, the rest rescaled
    roi_erase_min: float   # its sides, as fractions of the RoI's
    roi_erase_max: float
    max_log_residual: float   # clamp on dlog z and the log-size residuals
    min_depth_m: float
    min_size_m: float
    min_uncertainty: float   # μ = softplus(·) + this

    def validate(self, source: str = "cube") -> "CubeConfig":
        check_ranges(self, "cube", source)
        if not self.roi_erase_min <= self.roi_erase_max:
            raise MocaError(f"{source}: need 0 < roi_erase_min ≤ roi_erase_max ≤ 1, got "
                            f"{self.roi_erase_min}, {self.roi_erase_max}")
        return self
