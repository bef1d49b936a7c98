"""Fusion of decoder and skip features, then ×2 bilinear upsampling stages (channels halve each time).

Without autograd the forward runs on channels-last maps (what the transformer's tokens are, viewed
as a map; see `map_format`); activations run in place and, in eval mode, each BatchNorm is folded
into the convolution before it, so a 128×128 map is read and written once per layer, not three times.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

_ACTIVATIONS = {"relu": nn.ReLU, "gelu": nn.GELU}


def map_format() -> torch.memory_format:
    """Channels-last without autograd, NCHW with it: on a CPU (oneDNN) the convolution stack runs its
    forward faster channels-last, but its backward slower."""
    return torch.contiguous_format if torch.is_grad_enabled() else torch.channels_last


def act_(x: torch.Tensor, activation: nn.Module) -> torch.Tensor:
    """`activation` (an nn.ReLU or nn.GELU) applied in place where it can be (ReLU)."""
    return F.relu_(x) if isinstance(activation, nn.ReLU) else activation(x)


def conv_bn(conv: nn.Conv2d, bn: nn.BatchNorm2d, x: torch.Tensor) -> torch.Tensor:
    """bn(conv(x)); in eval mode as one convolution with the BatchNorm folded into its weights."""
    if bn.training or not bn.track_running_stats:
        return bn(conv(x))
    scale = bn.weight * torch.rsqrt(bn.running_var + bn.eps)
    shift = bn.running_mean if conv.bias is None else bn.running_mean - conv.bias
    bias = bn.bias - shift * scale
    return F.conv2d(x, conv.weight * scale[:, None, None, None], bias, conv.stride, conv.padding, conv.dilation,
                    conv.groups)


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
        conv1, bn1, act, conv2, bn2 = self.block
        y = conv_bn(conv2, bn2, act_(conv_bn(conv1, bn1, x), act))
        return act_(y.add_(x), self.activation)  # BatchNorm's backward needs its input, not its output


def upsample_stage(in_channels: int, out_channels: int, activation: str) -> nn.Sequential:
    act = _ACTIVATIONS[activation]
    return nn.Sequential(
        nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False),
        nn.Conv2d(in_channels, out_channels, 3, padding=1), nn.BatchNorm2d(out_channels), act(),
        ResBlock(out_channels, activation))


def _conv_bn_act_res(stage: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """The tail every stage shares: Conv, BN, act, ResBlock."""
    conv, bn, act, res = stage
    return res(act_(conv_bn(conv, bn, x), act))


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
        """(B, C, H, W) decoder and skip maps -> (B, C >> stages, H << stages, W << stages) in `map_format()`."""
        x = torch.cat([x, skip], dim=1).contiguous(memory_format=map_format())
        x = _conv_bn_act_res(self.fusion, x)
        for i in range(self.num_stages):
            stage = getattr(self, f"up{i + 1}")
            x = _conv_bn_act_res(stage[1:], stage[0](x))
        return x
