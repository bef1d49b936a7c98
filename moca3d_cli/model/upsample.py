"""Fusion of decoder and skip features, then ×2 bilinear upsampling stages (channels halve each time)."""

from __future__ import annotations

import torch
from torch import nn

_ACTIVATIONS = {"relu": nn.ReLU, "gelu": nn.GELU}


class ResBlock(nn.Module):
    """ReLU(x + BN(conv(ReLU(BN(conv(x))))))."""

    def __init__(self, channels: int, activation: str = "relu"):
        super().__init__()
        act = _ACTIVATIONS[activation]
        self.block = nn.Sequential(
            nn.Conv2d(channels, channels, 3, padding=1), nn.BatchNorm2d(channels), act(),
            nn.Conv2d(channels, channels, 3, padding=1), nn.BatchNorm2d(channels))
        self.activation = act()

    def forward(self, x):
        return self.activation(x + self.block(x))


def upsample_stage(in_channels: int, out_channels: int, activation: str) -> nn.Sequential:
    act = _ACTIVATIONS[activation]
    return nn.Sequential(
        nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
        nn.Conv2d(in_channels, out_channels, 3, padding=1), nn.BatchNorm2d(out_channels), act(),
        ResBlock(out_channels, activation))


class UpsampleLayer(nn.Module):
    """`fusion` (1×1 conv on [decoder, skip], BN, act, ResBlock) then `up1`, `up2`, … .
    With `num_stages` 0 it is the fusion alone (the direct-regression ablation reads it at grid size)."""

    def __init__(self, d_model: int, skip_channels: int, num_stages: int = 2, activation: str = "relu"):
        super().__init__()
        act = _ACTIVATIONS[activation]
        self.fusion = nn.Sequential(
            nn.Conv2d(d_model + skip_channels, d_model, 1), nn.BatchNorm2d(d_model), act(),
            ResBlock(d_model, activation))
        self.num_stages = num_stages
        for i in range(num_stages):
            self.add_module(f"up{i + 1}", upsample_stage(d_model >> i, d_model >> (i + 1), activation))

    @property
    def out_channels(self) -> int:
        return self.fusion[0].out_channels >> self.num_stages

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = self.fusion(torch.cat([x, skip], dim=1))
        for i in range(self.num_stages):
            x = getattr(self, f"up{i + 1}")(x)
        return x
