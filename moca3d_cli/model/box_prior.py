"""The box prior map: where each feature cell lies relative to the 2D box, on the patch-centre grid."""

from __future__ import annotations

import torch

PRIOR_CHANNELS = 4


def box_prior_map(box_norm: torch.Tensor, H: int, W: int, clamp: float, dtype=None) -> torch.Tensor:
    """(B, 4) x1,y1,x2,y2 in [0, 1] -> (B, 4, H, W): dx = (x−xc)/w, dy = (y−yc)/h, u = (x−x1)/w,
    v = (y−y1)/h at patch centres ((j+0.5)/W, (i+0.5)/H), clamped to ±clamp (no clamp if clamp ≤ 0)."""
    dtype = dtype or box_norm.dtype
    x1, y1, x2, y2 = (c[:, None, None, None].to(dtype) for c in box_norm.unbind(-1))
    w = (x2 - x1).clamp(min=1e-6)
    h = (y2 - y1).clamp(min=1e-6)
    ys = ((torch.arange(H, device=box_norm.device, dtype=dtype) + 0.5) / H)[:, None].expand(H, W)
    xs = ((torch.arange(W, device=box_norm.device, dtype=dtype) + 0.5) / W)[None, :].expand(H, W)
    prior = torch.cat([(xs - (x1 + x2) / 2) / w, (ys - (y1 + y2) / 2) / h, (xs - x1) / w, (ys - y1) / h], dim=1)
    return prior.clamp(-clamp, clamp) if clamp > 0 else prior
