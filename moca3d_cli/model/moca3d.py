"""MoCA3D: 3D box corners (heatmaps + soft-argmax) and per-corner virtual depths from a frozen
DINOv3 feature map and a 2D box.

features ─conv1x1─(+ gated box prior)─┬─ token masking ─ encoder ─ decoder(× box tokens) ─┐
                                      └──────────────── skip ───────────────────────────── fusion ─ up1 ─ up2 ─ heads
Attribute names are the reference's state-dict prefixes, so its 203-key checkpoints load as they are.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from ..config.model import MoCA3DConfig, paper_config
from ..errors import MocaError
from .box_embedding import BoxEmbedding
from .box_prior import PRIOR_CHANNELS, box_prior_map
from .direct import DirectHead
from .heads import DEPTHS, HEATMAPS, DenseHeads
from .position_encoding import PositionEmbeddingSine
from .soft_argmax import SoftArgmax2D, sample_depths
from .token_masking import sample_keep_mask
from .transformer import (
    TransformerDecoder,
    TransformerDecoderLayer,
    TransformerEncoder,
    TransformerEncoderLayer,
    compact_keys,
    guard_key_padding,
    patch_padding_mask,
)
from .upsample import UpsampleLayer, map_format


class ImageContext(NamedTuple):
    """What the head computes once per image, whichever its boxes (`MoCA3D.image_context`)."""

    features: torch.Tensor          # (I, d, H, W) the features' first 1×1 projection, in `map_format()`
    key_padding: torch.Tensor       # (I, H·W) bool: tokens whose whole patch is letterbox padding
    valid: torch.Tensor | None      # (I, 1, h, w) float, 1 on heatmap cells inside the picture (heatmap head)


class MoCA3D(nn.Module):
    # the batch keys `forward` takes, in order (inference.model_inputs)
    INPUTS = ("features", "box_norm", "padding_mask")

    def __init__(self, config: MoCA3DConfig):
        super().__init__()
        cfg = self.config = config.validate()
        d = cfg.d_model
        self.conv1x1 = nn.Conv2d(cfg.feature_channels, d, kernel_size=1)
        layer_args = (d, cfg.nhead, cfg.dim_feedforward, cfg.dropout, cfg.activation)
        self.transformer_encoder = TransformerEncoder(TransformerEncoderLayer(*layer_args), cfg.encoder_layers)
        self.transformer_decoder = TransformerDecoder(TransformerDecoderLayer(*layer_args), cfg.decoder_layers)
        self.position_encoding = PositionEmbeddingSine(d // 2, cfg.pe_temperature)
        self.box_embedding = BoxEmbedding(d, cfg.box_pe_temperature)
        if cfg.head == "heatmap":
            self.upsample = UpsampleLayer(d, d, cfg.upsample_stages, cfg.activation)
            self.prediction_heads = DenseHeads(self.upsample.out_channels, cfg.heatmap_bias_init)
            self.soft_argmax = SoftArgmax2D(cfg.soft_argmax_beta, cfg.soft_argmax_mask_padding)
        else:
            self.upsample = UpsampleLayer(d, d, 0, cfg.activation)
            self.direct_head = DirectHead(d, cfg.direct_roi_size, cfg.direct_compress_channels, cfg.direct_hidden,
                                          cfg.input_size, cfg.direct_max_depth)
        self.box_prior_proj = nn.Sequential(nn.Conv2d(PRIOR_CHANNELS, d, 1), nn.ReLU(inplace=True), nn.Conv2d(d, d, 1))
        self.box_prior_alpha_logit = nn.Parameter(torch.tensor(float(cfg.box_prior_init_logit)))
        if not cfg.use_box_prior:
            # Kept (frozen) so the checkpoint has the same keys with or without the prior.
            self.box_prior_proj.requires_grad_(False)
            self.box_prior_alpha_logit.requires_grad_(False)

    def forward(self, features: torch.Tensor, box_norm: torch.Tensor, padding_mask: torch.Tensor,
                return_decoder_feat: bool = False) -> dict[str, torch.Tensor]:
        """features (B, C, 32, 32), box_norm (B, 4) x1,y1,x2,y2 in [0, 1] of the letterbox,
        padding_mask (B, 512, 512) bool (True = padding) -> dict of `heatmaps` (B,8,128,128),
        `depth_maps` (B,8,128,128), `corners_px` (B,8,2) in the letterbox frame's pixels (model/postprocess.py
        decodes them), `depths_virtual` (B,8)
        [+ `decoder_feat` (B,d,32,32)]. The direct head returns corners_px and depths_virtual only."""
        self._check_inputs(features, box_norm, padding_mask)
        return self.boxes(self.image_context(features, padding_mask), box_norm, None, return_decoder_feat)

    def image_context(self, features: torch.Tensor, padding_mask: torch.Tensor) -> ImageContext:
        """The part of the forward pass that does not depend on the box, for I images: features
        (I, C, H, W), padding_mask (I, S, S). An image with several boxes needs it once (`boxes`' owner)."""
        # e.g. float16 straight from the feature store. Channels-last (without autograd, `map_format`)
        # from the first convolution on: (B, C, H, W) maps and (B, H·W, C) tokens are views of one another.
        features = features.to(self.conv1x1.weight.dtype).contiguous(memory_format=map_format())
        x = self.conv1x1(features)
        H, W = x.shape[-2:]
        valid = None
        if self.config.head == "heatmap":
            size = (H << self.config.upsample_stages, W << self.config.upsample_stages)
            valid = 1.0 - F.interpolate(padding_mask[:, None].float(), size=size, mode="nearest")
        return ImageContext(x, patch_padding_mask(padding_mask, (H, W)), valid)

    def boxes(self, ctx: ImageContext, box_norm: torch.Tensor, owner: torch.Tensor | None = None,
              return_decoder_feat: bool = False, depth_maps: bool = True) -> dict[str, torch.Tensor]:
        """`forward` for B boxes on the images of `ctx`: box_norm (B, 4), owner (B,) the index in `ctx` of each
        box's image (None: box i lies on image i). `depth_maps` False: no `depth_maps` output, the depth
        head runs only where `depths_virtual` samples it (inference)."""
        cfg = self.config
        x, key_padding, valid = ctx if owner is None else (None if t is None else t[owner] for t in ctx)
        x = x.contiguous(memory_format=map_format())      # indexing gives NCHW
        B, C, H, W = x.shape
        if cfg.use_box_prior:
            # In the input's precision, not autocast's: bf16 would quantise the ±4 offsets.
            prior = box_prior_map(box_norm, H, W, cfg.box_prior_clamp, dtype=x.dtype)
            if self.training and cfg.box_prior_dropout > 0.0:
                # Dropping the map (not the projection) still lets the projection biases through.
                drop = (torch.rand((B, 1, 1, 1) if cfg.augment_per_sample else (), device=x.device)
                        < cfg.box_prior_dropout)
                prior = torch.where(drop, torch.zeros_like(prior), prior)
            prior = prior.contiguous(memory_format=map_format())
            x = x + torch.sigmoid(self.box_prior_alpha_logit) * self.box_prior_proj(prior)
        skip = x  # the skip path sees the features before token masking

        keep = None
        if self.training and cfg.token_mask_prob > 0.0:
            keep = sample_keep_mask(B, H, W, x.device, cfg.token_mask_prob, cfg.mask_block_prob,
                                    cfg.block_mask_hw, cfg.augment_per_sample)
            x = x * keep.to(x.dtype)
            if cfg.mask_scale_by_keep_ratio:
                x = x / keep.to(x.dtype).mean(dim=(1, 2, 3), keepdim=True).clamp(min=1e-6)

        pos = self.position_encoding.tokens(H, W, x.device)                  # (1, HW, C)
        if keep is not None and cfg.exclude_masked_token_attn:
            key_padding = key_padding | ~keep.flatten(1)
        keys = compact_keys(guard_key_padding(key_padding), x.dtype)
        box_tokens = self.box_embedding(box_norm)                             # (B, 9, C)

        tokens = self.transformer_encoder(x.permute(0, 2, 3, 1).reshape(B, H * W, C), keys, pos)
        tokens = self.transformer_decoder(tokens, box_tokens, keys, pos)
        decoder_feat = tokens.view(B, H, W, C).permute(0, 3, 1, 2)           # channels-last (B, C, H, W)

        out = self._heads(self.upsample(decoder_feat, skip), box_norm, valid, depth_maps)
        if return_decoder_feat:
            out["decoder_feat"] = decoder_feat
        return out

    def _heads(self, fused: torch.Tensor, box_norm: torch.Tensor, valid: torch.Tensor | None,
               depth_maps: bool) -> dict[str, torch.Tensor]:
        """The fused, upsampled map -> corners in the letterbox frame's pixels and virtual depths (+ the maps)."""
        if self.config.head == "direct":
            return self.direct_head(fused, box_norm)
        maps = self.prediction_heads(fused) if depth_maps else {HEATMAPS: self.prediction_heads.heatmaps(fused)}
        heatmaps = maps[HEATMAPS] * valid
        coords = self.soft_argmax(heatmaps, valid)
        out = {"heatmaps": heatmaps, "corners_px": coords * (self.config.input_size / heatmaps.shape[-1])}
        if depth_maps:
            out.update(depth_maps=maps[DEPTHS], depths_virtual=sample_depths(maps[DEPTHS], coords))
        else:
            out["depths_virtual"] = self.prediction_heads.depths_at(fused, coords)
        return out

    def _check_inputs(self, features, box_norm, padding_mask) -> None:
        C = self.config.feature_channels
        if features.ndim != 4 or features.shape[1] != C:
            raise MocaError(f"model input: features have shape {tuple(features.shape)}, this model expects "
                            f"(B, {C}, H, W) — features from another backbone than the model was built for?")
        B, _, H, W = features.shape
        if tuple(box_norm.shape) != (B, 4):
            raise MocaError(f"model input: box_norm has shape {tuple(box_norm.shape)}, expected ({B}, 4)")
        if (padding_mask.ndim != 3 or padding_mask.shape[0] != B or padding_mask.shape[1] % H
                or padding_mask.shape[2] % W):
            raise MocaError(f"model input: padding_mask has shape {tuple(padding_mask.shape)}, expected "
                            f"({B}, S, S) with S a multiple of the feature grid {H}")


def build_model(config: MoCA3DConfig | None = None) -> MoCA3D:
    """A freshly initialised network (training mode) for `config` (default: the paper's)."""
    return MoCA3D(config or paper_config())
