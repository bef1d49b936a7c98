"""RoI-Align in plain torch (torchvision is not a dependency), with torchvision.ops.roi_align's semantics.

Each output bin averages `sampling_ratio`² bilinear samples on a regular grid inside the bin
(adaptive ceil(bin size) samples when sampling_ratio ≤ 0). A sample more than one cell outside
the map counts as 0; one within a cell of the border is clamped onto it. `aligned=True` shifts
the box by half a pixel so that box coordinates are continuous (pixel i spans [i, i+1)).
Differentiable with respect to the features (gather backward).
"""

from __future__ import annotations

import math

import torch


def _as_rois(boxes, device, dtype) -> torch.Tensor:
    """(K, 5) [batch_index, x1, y1, x2, y2] from a (K, 5) tensor or a list of (K_i, 4) per image."""
    if isinstance(boxes, (list, tuple)):
        rois = [torch.cat([torch.full((len(b), 1), i, dtype=dtype, device=device), b.to(device, dtype)], dim=1)
                for i, b in enumerate(boxes)]
        return torch.cat(rois) if rois else torch.zeros((0, 5), dtype=dtype, device=device)
    if boxes.ndim != 2 or boxes.shape[1] != 5:
        raise ValueError(f"boxes must be (K, 5) [batch_index, x1, y1, x2, y2] or a list of (K_i, 4), "
                         f"got {tuple(boxes.shape)}")
    return boxes.to(device, dtype)


def _axis_samples(start, length, bins: int, grid: int, size: int):
    """Sample positions along one axis -> low index, high index, low weight, high weight, in-range,
    each (K, bins·grid)."""
    K = start.shape[0]
    step = (length / bins)[:, None]
    offs = (torch.arange(bins * grid, device=start.device, dtype=start.dtype) // grid)[None, :]
    sub = ((torch.arange(bins * grid, device=start.device, dtype=start.dtype) % grid) + 0.5)[None, :] / grid
    pos = start[:, None] + (offs + sub) * step
    inside = (pos >= -1.0) & (pos <= size)
    pos = pos.clamp(min=0.0)
    low = pos.floor().long().clamp(max=size - 1)
    at_edge = low >= size - 1
    high = torch.where(at_edge, low, low + 1)
    frac = torch.where(at_edge, torch.zeros_like(pos), pos - low.to(pos.dtype))
    return low.view(K, -1), high.view(K, -1), (1.0 - frac) * inside, frac * inside


def roi_align(features: torch.Tensor, boxes, output_size, spatial_scale: float = 1.0,
              sampling_ratio: int = -1, aligned: bool = False) -> torch.Tensor:
    """features (N, C, H, W), boxes (K, 5) [batch_index, x1, y1, x2, y2] in input coordinates
    (× spatial_scale gives feature coordinates) or a list of (K_i, 4) -> (K, C, ph, pw)."""
    ph, pw = (output_size, output_size) if isinstance(output_size, int) else tuple(output_size)
    N, C, H, W = features.shape
    # Sample positions in at least float32: in bf16 a 512-px box coordinate would be off by up to 2 px.
    rois = _as_rois(boxes, features.device, torch.float64 if features.dtype == torch.float64 else torch.float32)
    if rois.shape[0] == 0:
        return features.new_zeros((0, C, ph, pw))
    if sampling_ratio <= 0:
        # The adaptive grid differs per box; align each box on its own.
        return torch.cat([_roi_align_grid(features, rois[k:k + 1], ph, pw, spatial_scale, None, aligned)
                          for k in range(rois.shape[0])])
    return _roi_align_grid(features, rois, ph, pw, spatial_scale, sampling_ratio, aligned)


def _roi_align_grid(features, rois, ph, pw, spatial_scale, sampling_ratio, aligned):
    N, C, H, W = features.shape
    K = rois.shape[0]
    offset = 0.5 if aligned else 0.0
    x1 = rois[:, 1] * spatial_scale - offset
    y1 = rois[:, 2] * spatial_scale - offset
    roi_w = rois[:, 3] * spatial_scale - offset - x1
    roi_h = rois[:, 4] * spatial_scale - offset - y1
    if not aligned:  # legacy behaviour: boxes are at least one cell
        roi_w, roi_h = roi_w.clamp(min=1.0), roi_h.clamp(min=1.0)
    if sampling_ratio is None:
        gh = math.ceil(float(roi_h[0]) / ph)
        gw = math.ceil(float(roi_w[0]) / pw)
        if gh <= 0 or gw <= 0:  # an empty box has no samples: torchvision gives 0
            return features.new_zeros((K, C, ph, pw))
    else:
        gh = gw = sampling_ratio
    yl, yh, wyl, wyh = _axis_samples(y1, roi_h, ph, gh, H)       # (K, ph·gh)
    xl, xh, wxl, wxh = _axis_samples(x1, roi_w, pw, gw, W)       # (K, pw·gw)

    flat = features.flatten(2)[rois[:, 0].long()]                 # (K, C, H·W)
    out = 0
    for yi, wy in ((yl, wyl), (yh, wyh)):
        for xi, wx in ((xl, wxl), (xh, wxh)):
            idx = (yi[:, :, None] * W + xi[:, None, :]).view(K, 1, -1).expand(K, C, -1)
            vals = torch.gather(flat, 2, idx).view(K, C, yi.shape[1], xi.shape[1])
            out = out + vals * (wy[:, None, :, None] * wx[:, None, None, :]).to(vals.dtype)
    return out.view(K, C, ph, gh, pw, gw).mean(dim=(3, 5))
