"""Feature-space augmentation for training on cached DINOv3 maps (spec/model.md §7, fixed per §8).

A sample is a dict of tensors: `features` (C, h, w) float, `padding_mask` (S, S) bool (True =
padding), `corners_norm` (8, 2), `depth_virtual` (8,), `box_norm` (4,) x1,y1,x2,y2, all in [0, 1]
of the square letterbox frame. The feature map covers the same frame, so normalised coordinate x
sits at grid coordinate 2x − 1 of `affine_grid` (align_corners=False) and one rotation moves both.

Order as the reference: rotation, flip, then (from `noise_start_epoch`) feature noise and box jitter.
Randomness comes only from the `torch.Generator` passed in, so a sample's augmentation is a pure
function of its seed — the same in any DataLoader worker, with any number of workers, after resume.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..geometry import FLIP_INDEX, canonical_order

_FLIP = torch.as_tensor(FLIP_INDEX)


@dataclass
class AugConfig:
    enabled: bool = True
    flip_prob: float = 0.4
    rotation_deg: float = 10.0          # angle uniform in ±rotation_deg, positive = counter-clockwise on screen
    feature_noise_sigma: float = 0.01   # N(0, σ²) on the raw features
    box_jitter_sigma: float = 0.02      # N(0, σ²) on each normalised box coordinate
    noise_start_epoch: int = 5          # noise and jitter from this (0-indexed) epoch on


def hflip(sample: dict) -> dict:
    """Mirror left-right; corners and depths re-indexed so the bottom/top quartets stay sorted by u."""
    out = dict(sample)
    out["features"] = sample["features"].flip(-1)
    out["padding_mask"] = sample["padding_mask"].flip(-1)
    corners = sample["corners_norm"].clone()
    corners[:, 0] = 1.0 - corners[:, 0]
    out["corners_norm"] = corners[_FLIP]
    out["depth_virtual"] = sample["depth_virtual"][_FLIP]
    x1, y1, x2, y2 = sample["box_norm"].unbind(-1)
    out["box_norm"] = torch.stack([1.0 - x2, y1, 1.0 - x1, y2])
    return out


def _rotation(angle_deg: float) -> torch.Tensor:
    """2×2 matrix turning points counter-clockwise on screen (image y points down)."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, s], [-s, c]], dtype=torch.float32)


def rotate_points(points_norm: torch.Tensor, angle_deg: float) -> torch.Tensor:
    """(…, 2) normalised points turned about the frame centre (0.5, 0.5), like `rotate` turns the map."""
    rot = _rotation(angle_deg).to(points_norm.dtype)
    return (points_norm - 0.5) @ rot.T + 0.5


def _rotate_map(x: torch.Tensor, angle_deg: float, mode: str) -> torch.Tensor:
    """(C, h, w) map turned about its centre; content from outside the frame is 0."""
    # affine_grid maps output coordinates to input coordinates: the inverse rotation (its transpose).
    inv = _rotation(angle_deg).T
    theta = torch.cat([inv, torch.zeros(2, 1)], dim=1)[None]
    grid = F.affine_grid(theta, [1, x.shape[0], x.shape[1], x.shape[2]], align_corners=False)
    return F.grid_sample(x[None], grid.to(x.dtype), mode=mode, padding_mode="zeros", align_corners=False)[0]


def rotate(sample: dict, angle_deg: float) -> dict:
    """In-plane rotation of features, padding mask and labels in the same direction.

    Features: bilinear, zero fill. Mask: nearest, area turned in from outside the frame is padding.
    Corners are re-sorted to the canonical order of the rotated image (a turn can swap which corners
    are lowest), depths follow; the box becomes the axis-aligned hull of its turned corners, clamped.
    """
    out = dict(sample)
    out["features"] = _rotate_map(sample["features"], angle_deg, "bilinear")
    valid = (~sample["padding_mask"]).to(torch.float32)[None]
    out["padding_mask"] = _rotate_map(valid, angle_deg, "nearest")[0] < 0.5
    corners = rotate_points(sample["corners_norm"], angle_deg)
    order = torch.as_tensor(canonical_order(corners.numpy()))
    out["corners_norm"] = corners[order]
    out["depth_virtual"] = sample["depth_virtual"][order]
    x1, y1, x2, y2 = sample["box_norm"].unbind(-1)
    box_pts = rotate_points(torch.stack([torch.stack([x1, y1]), torch.stack([x2, y1]),
                                         torch.stack([x1, y2]), torch.stack([x2, y2])]), angle_deg)
    out["box_norm"] = torch.cat([box_pts.min(0).values, box_pts.max(0).values]).clamp(0.0, 1.0)
    return out


def feature_noise(sample: dict, sigma: float, generator: torch.Generator) -> dict:
    out = dict(sample)
    f = sample["features"]
    out["features"] = f + sigma * torch.randn(f.shape, generator=generator, dtype=f.dtype)
    return out


def box_jitter(sample: dict, sigma: float, generator: torch.Generator) -> dict:
    """Independent noise on the 4 coordinates, clamped to the frame; x1 ≤ x2 and y1 ≤ y2 are kept."""
    out = dict(sample)
    b = (sample["box_norm"] + sigma * torch.randn(4, generator=generator)).clamp(0.0, 1.0)
    out["box_norm"] = torch.stack([torch.minimum(b[0], b[2]), torch.minimum(b[1], b[3]),
                                   torch.maximum(b[0], b[2]), torch.maximum(b[1], b[3])])
    return out


class FeatureAugment:
    """The training augmentation; `epoch` travels with each sample so workers always know it."""

    def __init__(self, cfg: AugConfig):
        self.cfg = cfg

    def __call__(self, sample: dict, epoch: int, generator: torch.Generator) -> dict:
        cfg = self.cfg
        if not cfg.enabled:
            return sample
        # Draw every random number unconditionally so one option does not shift another's stream.
        u = torch.rand(2, generator=generator)
        angle = float((2 * u[0] - 1) * cfg.rotation_deg)
        if cfg.rotation_deg > 0:
            sample = rotate(sample, angle)
        if u[1] < cfg.flip_prob:
            sample = hflip(sample)
        if epoch >= cfg.noise_start_epoch:
            if cfg.feature_noise_sigma > 0:
                sample = feature_noise(sample, cfg.feature_noise_sigma, generator)
            if cfg.box_jitter_sigma > 0:
                sample = box_jitter(sample, cfg.box_jitter_sigma, generator)
        return sample
