"""Token masking (training only): drop feature tokens in 4×4 blocks or independently at random.

The random draws follow the reference's order (mode gate, block seeds, random keep, empty-sample
fallback), so a seeded run consumes the generator the same way.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def block_keep_mask(B: int, H: int, W: int, mask_prob: float, block_hw: int, device) -> torch.Tensor:
    """(B, 1, H, W) bool: seeds with rate γ grown to block_hw×block_hw blocks, so that about
    `mask_prob` of the grid is dropped (DropBlock's γ)."""
    bh, bw = min(block_hw, H), min(block_hw, W)
    gamma = (mask_prob * H * W) / float(bh * bw * max(H - bh + 1, 1) * max(W - bw + 1, 1))
    seeds = (torch.rand((B, 1, H, W), device=device) < min(max(gamma, 0.0), 1.0)).float()
    dropped = F.max_pool2d(seeds, kernel_size=(bh, bw), stride=1, padding=(bh // 2, bw // 2))
    return ~(dropped[..., :H, :W] > 0)


def ensure_one_kept(keep: torch.Tensor) -> torch.Tensor:
    """A sample with no kept token keeps one random token."""
    B, _, H, W = keep.shape
    flat = keep.flatten(1)
    pick = torch.randint(0, H * W, (B, 1), device=keep.device)
    fallback = torch.zeros_like(flat).scatter_(1, pick, True)
    return torch.where((flat.sum(1) == 0)[:, None], fallback, flat).view(B, 1, H, W)


def sample_keep_mask(B: int, H: int, W: int, device, mask_prob: float, block_prob: float, block_hw: int,
                     per_sample: bool = False) -> torch.Tensor:
    """(B, 1, H, W) bool keep mask. Block vs random mode is one draw per batch (reference) or per sample."""
    use_block = torch.rand((B, 1, 1, 1) if per_sample else (), device=device) < block_prob
    keep_block = block_keep_mask(B, H, W, mask_prob, block_hw, device)
    keep_rand = torch.rand((B, 1, H, W), device=device) >= mask_prob
    return ensure_one_kept(torch.where(use_block, keep_block, keep_rand))
