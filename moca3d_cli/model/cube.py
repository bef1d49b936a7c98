"""MoCA3D-Cube: a parametric 3D box (centre, size, rotation, uncertainty) from MoCA3D's outputs.

The adapter (paper §3.5, supplementary A.3) reads MoCA3D's 8 corner–depth pairs, its decoder
feature and the intrinsics K:

* geometric priors: the corners back-projected to camera points P_i; centre prior C0 = mean P_i
  (exact for a true box), isotropic size prior s0 = (2/√3)·mean ‖P_i − C0‖ (a cube's half diagonal
  is s·√3/2);
* hand-built features: per corner (x_n − mean x_n, y_n − mean y_n, log z − log mean z) with
  x_n = (u − cx)/fx, y_n = (v − cy)/fy (24), and the global terms mean x_n, mean y_n, z0 = mean z,
  X0, Y0 (5);
* RoI-Align 7×7 of the decoder feature on the 2D box → 1×1 conv → ReLU → global average pool →
  LayerNorm → dropout (128), with random erasing of one RoI rectangle in training;
* LayerNorm → Linear → LayerNorm → ReLU → dropout → Linear to 13 outputs: centre residual
  (dx_n, dy_n, dlog z), log-size residual (3), 6D allocentric rotation, uncertainty μ.

Unlike the reference, which back-projects 512-letterbox pixels with the original K and virtual
depth (docs/differences.md, MoCA3D-Cube), the corners are back-projected in original-image pixels with metric
depth, so the priors are metric and a zero residual means "the box the corners describe".
"""

from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F
from torch import nn

from ..config.model import CubeConfig, MoCA3DConfig
from ..geometry.rotation import allocentric_to_egocentric, box_corners, rotation_6d_to_matrix
from .moca3d import MoCA3D
from .roi_align import roi_align

NUM_OUTPUTS = 13
NUM_HAND_FEATURES = 8 * 3 + 5
_IDENTITY_6D = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)


# MoCA3DConfig fields that only act in training; the rest of a fine-tuned network's config is its checkpoint's.
TRAINING_FIELDS = ("dropout", "box_prior_dropout", "token_mask_prob", "mask_block_prob", "block_mask_hw",
                   "exclude_masked_token_attn", "mask_scale_by_keep_ratio", "augment_per_sample")


def fine_tune_config(checkpoint: MoCA3DConfig, recipe: MoCA3DConfig) -> MoCA3DConfig:
    """The MoCA3D config for fine-tuning a checkpoint: its architecture, the recipe's training behaviour."""
    return dataclasses.replace(checkpoint, **{k: getattr(recipe, k) for k in TRAINING_FIELDS})


def to_image_frame(corners_letterbox_px: torch.Tensor, depths_virtual: torch.Tensor, letterbox: torch.Tensor,
                   virtual_per_m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """MoCA3D's corners (B, 8, 2) in its letterbox frame's pixels and virtual depths (B, 8) -> original-image
    pixels and metres, with samples.h5's letterbox rows (scale, pad_left, pad_top, ·) and
    virtual_per_m (B,) = H / f_y. The adapter's input inside the network, differentiable; what is reported
    of the outputs is model/postprocess.py's."""
    lb = letterbox.float()
    corners_px = (corners_letterbox_px.float() - lb[:, None, 1:3]) / lb[:, 0, None, None]
    return corners_px, depths_virtual.float() / virtual_per_m.float()[:, None]


def geometric_priors(corners_px: torch.Tensor, depths_m: torch.Tensor, K: torch.Tensor,
                     min_depth_m: float = 1e-6, min_size_m: float = 1e-3) -> dict[str, torch.Tensor]:
    """Corners (B, 8, 2) in original-image pixels, metric depths (B, 8), K (B, 3, 3) ->

    `points_m` (B, 8, 3) back-projected corners, `centre_prior_m` (B, 3) their mean, `size_prior_m`
    (B,) the isotropic size (2/√3)·mean distance to it, `ray_norm` (B, 8, 2) (x_n, y_n), `depth_m`
    (B, 8) the clamped depths."""
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
    cx, cy = K[:, 0, 2, None], K[:, 1, 2, None]
    x_n = (corners_px[..., 0] - cx) / fx
    y_n = (corners_px[..., 1] - cy) / fy
    z = depths_m.clamp(min=min_depth_m)
    points = torch.stack([x_n * z, y_n * z, z], dim=-1)
    centre = points.mean(dim=1)
    radius = (points - centre[:, None]).norm(dim=-1).mean(dim=1)
    size = (2.0 / math.sqrt(3.0) * radius).clamp(min=min_size_m)
    return {"points_m": points, "centre_prior_m": centre, "size_prior_m": size,
            "ray_norm": torch.stack([x_n, y_n], dim=-1), "depth_m": z}


def hand_features(priors: dict[str, torch.Tensor]) -> torch.Tensor:
    """(B, 29): the 24 per-corner offsets and the 5 global terms of the module docstring."""
    ray, z = priors["ray_norm"], priors["depth_m"]
    mean_ray = ray.mean(dim=1)
    z0 = z.mean(dim=1)
    local = torch.cat([ray - mean_ray[:, None], (z.log() - z0.log()[:, None])[..., None]], dim=-1)   # (B, 8, 3)
    centre = priors["centre_prior_m"]
    glob = torch.stack([mean_ray[:, 0], mean_ray[:, 1], z0, centre[:, 0], centre[:, 1]], dim=-1)
    return torch.cat([local.flatten(1), glob], dim=-1)


def erase_rois(roi: torch.Tensor, prob: float, side_min: float, side_max: float) -> torch.Tensor:
    """Zero one random rectangle (sides side_min..side_max of the RoI's) in a `prob` share of the
    RoIs (B, C, h, w), rescaling the rest by 1 / kept fraction."""
    B, _, h, w = roi.shape
    dev = roi.device
    u = torch.rand(B, 5, device=dev)
    hh = (side_min + (side_max - side_min) * u[:, 0]).mul(h).round().clamp(1, h)
    ww = (side_min + (side_max - side_min) * u[:, 1]).mul(w).round().clamp(1, w)
    top = ((h - hh + 1) * u[:, 2]).floor().clamp(max=h - hh)
    left = ((w - ww + 1) * u[:, 3]).floor().clamp(max=w - ww)
    rows = torch.arange(h, device=dev)[None, :]
    cols = torch.arange(w, device=dev)[None, :]
    in_rows = (rows >= top[:, None]) & (rows < (top + hh)[:, None])
    in_cols = (cols >= left[:, None]) & (cols < (left + ww)[:, None])
    erased = (in_rows[:, :, None] & in_cols[:, None, :]) & (u[:, 4] < prob)[:, None, None]
    keep = (~erased).to(roi.dtype)
    scale = (h * w) / keep.sum(dim=(1, 2)).clamp(min=1.0)
    return roi * (keep * scale[:, None, None])[:, None]


class CubeHead(nn.Module):
    """The adapter proper (weights under `cube.` in a checkpoint)."""

    def __init__(self, config: CubeConfig, feature_channels: int, input_size: int, patch_size: int):
        super().__init__()
        cfg = self.config = config.validate()
        self.input_size, self.spatial_scale = input_size, 1.0 / patch_size
        self.roi_reduce = nn.Sequential(nn.Conv2d(feature_channels, cfg.roi_channels, 1), nn.ReLU(inplace=True),
                                        nn.AdaptiveAvgPool2d(1))
        self.roi_norm = nn.LayerNorm(cfg.roi_channels)
        self.roi_dropout = nn.Dropout(cfg.dropout)
        n_in = NUM_HAND_FEATURES + cfg.roi_channels
        self.mlp = nn.Sequential(nn.LayerNorm(n_in), nn.Linear(n_in, cfg.hidden), nn.LayerNorm(cfg.hidden),
                                 nn.ReLU(inplace=True), nn.Dropout(cfg.dropout), nn.Linear(cfg.hidden, NUM_OUTPUTS))
        # Start at the priors with an allocentric identity: small residuals, and the 6D output away
        # from 0, where Gram-Schmidt is undefined.
        last = self.mlp[-1]
        with torch.no_grad():
            last.weight.mul_(0.01)
            last.bias.zero_()
            last.bias[6:12] = torch.tensor(_IDENTITY_6D)

    def forward(self, corners_px: torch.Tensor, depths_m: torch.Tensor, K: torch.Tensor,
                decoder_feat: torch.Tensor, box_norm: torch.Tensor) -> dict[str, torch.Tensor]:
        """corners_px (B, 8, 2) original-image pixels, depths_m (B, 8), K (B, 3, 3), decoder_feat
        (B, d, g, g), box_norm (B, 4) in the letterbox -> the box (see `MoCA3DCube.forward`)."""
        cfg = self.config
        B = corners_px.shape[0]
        # The geometry in float32 whatever the autocast: exp, atan2 and Gram-Schmidt in bf16 would
        # move a 30 m box by decimetres.
        with torch.autocast(corners_px.device.type, enabled=False):
            priors = geometric_priors(corners_px.float(), depths_m.float(), K.float(), cfg.min_depth_m, cfg.min_size_m)
            hand = hand_features(priors)
        rois = torch.cat([torch.arange(B, device=box_norm.device, dtype=torch.float32)[:, None],
                          box_norm.float() * self.input_size], dim=1)
        roi = roi_align(decoder_feat, rois, cfg.roi_size, self.spatial_scale, cfg.roi_sampling_ratio, aligned=True)
        if self.training and cfg.roi_erase_prob > 0:
            roi = erase_rois(roi, cfg.roi_erase_prob, cfg.roi_erase_min, cfg.roi_erase_max)
        roi = self.roi_dropout(self.roi_norm(self.roi_reduce(roi).flatten(1)))
        raw = self.mlp(torch.cat([hand.to(roi.dtype), roi], dim=1))

        with torch.autocast(corners_px.device.type, enabled=False):
            raw = raw.float()
            lim = cfg.max_log_residual
            centre_prior = priors["centre_prior_m"]
            z0 = centre_prior[:, 2]
            z = z0 * raw[:, 2].clamp(-lim, lim).exp()
            # (x0, y0) = C0's ray, so a zero residual gives back the centre prior.
            x = (centre_prior[:, 0] / z0 + raw[:, 0]) * z
            y = (centre_prior[:, 1] / z0 + raw[:, 1]) * z
            centre = torch.stack([x, y, z], dim=-1)
            size = priors["size_prior_m"][:, None] * raw[:, 3:6].clamp(-lim, lim).exp()
            R_allo = rotation_6d_to_matrix(raw[:, 6:12])
            R = allocentric_to_egocentric(R_allo, centre)
            return {"cube_centre_m": centre, "cube_size_m": size, "cube_rotation_6d": raw[:, 6:12],
                    "cube_rotation_allo": R_allo, "cube_rotation": R,
                    "cube_uncertainty": F.softplus(raw[:, 12]) + cfg.min_uncertainty,
                    "cube_corners_m": box_corners(centre, size, R),
                    "cube_centre_prior_m": centre_prior, "cube_size_prior_m": priors["size_prior_m"]}


class MoCA3DCube(nn.Module):
    """MoCA3D (`moca`) with the Cube adapter (`cube`) on its corners, depths and decoder feature."""

    INPUTS = MoCA3D.INPUTS + ("K", "letterbox", "virtual_per_m")

    def __init__(self, moca: MoCA3D, config: CubeConfig):
        super().__init__()
        self.moca = moca
        mc = moca.config
        self.cube = CubeHead(config, mc.d_model, mc.input_size, mc.patch_size)

    @property
    def config(self):
        return self.moca.config

    def forward(self, features: torch.Tensor, box_norm: torch.Tensor, padding_mask: torch.Tensor,
                K: torch.Tensor, letterbox: torch.Tensor, virtual_per_m: torch.Tensor) -> dict[str, torch.Tensor]:
        """MoCA3D's inputs plus K (B, 3, 3) of the original image, letterbox (B, 4) rows (scale,
        pad_left, pad_top, ·) and virtual_per_m (B,) = H / f_y -> MoCA3D's outputs (with
        `decoder_feat`) plus `cube_corners_m` (B, 8, 3) camera-frame box in Omni3D vertex order,
        `cube_centre_m` (B, 3), `cube_size_m` (B, 3) along the box's local x, y, z,
        `cube_rotation` (B, 3, 3) object-to-camera, `cube_rotation_allo` (B, 3, 3),
        `cube_rotation_6d` (B, 6), `cube_uncertainty` (B,), `cube_centre_prior_m` (B, 3),
        `cube_size_prior_m` (B,)."""
        out = self.moca(features, box_norm, padding_mask, return_decoder_feat=True)
        return self.adapt(out, box_norm, K, letterbox, virtual_per_m)

    def image_context(self, features: torch.Tensor, padding_mask: torch.Tensor):
        """MoCA3D's per-image part (`MoCA3D.image_context`): the adapter needs nothing per image."""
        return self.moca.image_context(features, padding_mask)

    def boxes(self, ctx, box_norm: torch.Tensor, owner: torch.Tensor | None = None, *, K: torch.Tensor,
              letterbox: torch.Tensor, virtual_per_m: torch.Tensor, depth_maps: bool = True) -> dict[str, torch.Tensor]:
        """`forward` for B boxes on the images of `ctx` (`MoCA3D.boxes`), with each box's K, letterbox row and
        virtual_per_m."""
        out = self.moca.boxes(ctx, box_norm, owner, return_decoder_feat=True, depth_maps=depth_maps)
        return self.adapt(out, box_norm, K, letterbox, virtual_per_m)

    def adapt(self, out: dict[str, torch.Tensor], box_norm: torch.Tensor, K: torch.Tensor, letterbox: torch.Tensor,
              virtual_per_m: torch.Tensor) -> dict[str, torch.Tensor]:
        """MoCA3D's outputs `out` (with `decoder_feat`) with the adapter's box added (`forward`'s keys)."""
        corners_px, depths_m = to_image_frame(out["corners_px"], out["depths_virtual"], letterbox, virtual_per_m)
        out.update(self.cube(corners_px, depths_m, K, out["decoder_feat"], box_norm))
        return out
