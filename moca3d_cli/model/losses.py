"""MoCA3D training losses (the recipe's `loss:` section).

Heatmap head: w_c·L_coarse + w_f·L_fine + w_d·L_depth, with
- L_coarse: SmoothL1(β coarse_beta) between predicted and Gaussian target heatmaps, weighted `peak`
  where the target exceeds `threshold` (else 1) and 0 in padding, normalised by the weight sum;
- L_fine: SmoothL1(β fine_beta) between soft-argmax corners / the letterbox side and the normalised targets;
- L_depth: SmoothL1(β depth_beta) between every depth map and its corner's target depth (broadcast),
  weighted by the detached predicted heatmap in the valid area, normalised by the weight sum.
Direct head (no heatmaps in the outputs): SmoothL1(β direct_beta) on normalised corners and on depths
/ max_depth. The β values and weights are the recipe's (`pipelines/omni3d_paper.yaml`).

The epoch schedule (progress p = epoch / num_epochs): w_c falls linearly start→end over all
epochs. While p < warmup_threshold only the heatmap loss is on. After it, with
a = (p − warmup)/(1 − warmup), `reference` (what the released weights were trained with) steps
fine to start_fine and depth to start_depth, then ramps both linearly towards their end values;
`paper` ramps fine 0→end_fine and depth 0→end_depth.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..config.train import LossConfig


def loss_weights(cfg: LossConfig, epoch: int, num_epochs: int) -> tuple[float, float, float]:
    """(w_coarse, w_fine, w_depth) for a 0-indexed epoch, constant within the epoch."""
    p = epoch / num_epochs
    w_coarse = cfg.start_coarse + p * (cfg.end_coarse - cfg.start_coarse)
    if p < cfg.warmup_threshold:
        return w_coarse, 0.0, 0.0
    a = (p - cfg.warmup_threshold) / (1.0 - cfg.warmup_threshold)
    start_fine, start_depth = (cfg.start_fine, cfg.start_depth) if cfg.schedule == "reference" else (0.0, 0.0)
    return (w_coarse, start_fine + a * (cfg.end_fine - start_fine),
            start_depth + a * (cfg.end_depth - start_depth))


def valid_mask(padding_mask: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B, S, S) bool padding -> (B, 1, h, w) float, 1 = image; nearest, as the network masks its heatmaps."""
    return 1.0 - F.interpolate(padding_mask[:, None].float(), size=size, mode="nearest")


def target_heatmaps(corners_norm: torch.Tensor, size: int, sigma_scale: float = 0.2,
                    min_denom: float = 2.0) -> torch.Tensor:
    """(B, 8, 2) normalised corners -> (B, 8, size, size) Gaussians with peak 1.

    Centres are clamp(c, 0, (size−1)/size)·size in heatmap-index units (the network's soft-argmax
    convention); 2σ² = max((sigma_scale·r_i)², min_denom) with r_i corner i's distance to the
    mean of the 8, so a larger box gets wider targets.
    """
    g = corners_norm.float().clamp(0.0, (size - 1) / size) * size
    r = torch.linalg.vector_norm(g - g.mean(dim=1, keepdim=True), dim=-1)
    denom = (sigma_scale * r).pow(2).clamp(min=min_denom)[..., None, None]
    ticks = torch.arange(size, dtype=torch.float32, device=corners_norm.device)
    dx = ticks.view(1, 1, 1, size) - g[..., 0, None, None]
    dy = ticks.view(1, 1, size, 1) - g[..., 1, None, None]
    return torch.exp(-(dx.pow(2) + dy.pow(2)) / denom)


def _weighted_mean(loss: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    return (loss * weight).sum() / (weight.sum() + 1e-8)


class MoCA3DLoss(nn.Module):
    """`MoCA3DLoss(cfg)(outputs, batch, epoch, num_epochs)` -> dict of total, loss_corners,
    loss_depths, loss_coarse, loss_fine (tensors) and weight_coarse/fine/depth (floats).

    batch: `padding_mask` (B, S, S) bool, `corners_norm` (B, 8, 2), `depth_virtual` (B, 8).
    `loss_corners` = w_c·L_coarse + w_f·L_fine; `loss_depths` is the unweighted L_depth.
    `input_size_px` is the letterbox side the network's `corners_px` are in (its `model.input_size`).
    """

    TARGETS = ()   # ground truth beyond a training item's: none

    def __init__(self, cfg: LossConfig, input_size_px: int):
        super().__init__()
        self.cfg = cfg
        self.input_size_px = input_size_px

    def forward(self, outputs: dict, batch: dict, epoch: int, num_epochs: int) -> dict:
        if "heatmaps" not in outputs:
            return self._direct(outputs, batch)
        cfg = self.cfg
        w_coarse, w_fine, w_depth = loss_weights(cfg, epoch, num_epochs)
        heatmaps = outputs["heatmaps"].float()
        B, K, H, W = heatmaps.shape
        valid = valid_mask(batch["padding_mask"], (H, W))
        target = target_heatmaps(batch["corners_norm"], H, cfg.sigma_scale, cfg.min_denom) * valid
        weight = torch.where(target > cfg.threshold, cfg.peak, 1.0) * valid
        loss_coarse = _weighted_mean(F.smooth_l1_loss(heatmaps, target, reduction="none", beta=cfg.coarse_beta), weight)
        loss_fine = F.smooth_l1_loss(outputs["corners_px"].float() / self.input_size_px, batch["corners_norm"].float(),
                                     beta=cfg.fine_beta)
        depth_target = batch["depth_virtual"].float().clamp(1e-4, cfg.max_depth)[..., None, None].expand(B, K, H, W)
        loss_depths = _weighted_mean(
            F.smooth_l1_loss(outputs["depth_maps"].float(), depth_target, reduction="none", beta=cfg.depth_beta),
            heatmaps.detach() * valid)
        loss_corners = w_coarse * loss_coarse + w_fine * loss_fine
        return {"total": loss_corners + w_depth * loss_depths, "loss_corners": loss_corners,
                "loss_depths": loss_depths, "loss_coarse": loss_coarse, "loss_fine": loss_fine,
                "weight_coarse": w_coarse, "weight_fine": w_fine, "weight_depth": w_depth}

    def _direct(self, outputs: dict, batch: dict) -> dict:
        cfg = self.cfg
        loss_fine = F.smooth_l1_loss(outputs["corners_px"].float() / self.input_size_px, batch["corners_norm"].float(),
                                     beta=cfg.direct_beta)
        loss_depths = F.smooth_l1_loss(outputs["depths_virtual"].float() / cfg.max_depth,
                                       (batch["depth_virtual"].float() / cfg.max_depth).clamp(0.0, 1.0),
                                       beta=cfg.direct_beta)
        loss_corners = cfg.direct_weight_fine * loss_fine
        zero = loss_fine.new_zeros(())
        return {"total": loss_corners + cfg.direct_weight_depth * loss_depths, "loss_corners": loss_corners,
                "loss_depths": loss_depths, "loss_coarse": zero, "loss_fine": loss_fine,
                "weight_coarse": 0.0, "weight_fine": cfg.direct_weight_fine, "weight_depth": cfg.direct_weight_depth}
