"""The sections of the demo's stages: `demo:` (moca3d demo), `pretrain:` (moca3d pretrain-backbone)
and `demo_model:` (moca3d train-demo-model)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ..errors import MocaError

MIN_SEED = 1000          # the demo's scenes use seeds below this


@dataclass
class DemoConfig:
    """The recipe's `demo:` section: the parts of the demo that are not a stage's section."""

    images: int                 # synthetic images over all sources and splits
    backbone: Literal["pretrained", "random"]
    backbone_depth: int         # the random DINOv3 ViT's blocks and heads (its width is model.feature_channels)
    backbone_heads: int
    # shipped: fine-tune the packaged demo model (weights/demo_model.safetensors) at `finetune_lr`;
    # none: train the recipe's network from scratch at train.lr.
    init: Literal["shipped", "none"]
    finetune_lr: float


@dataclass
class PretrainConfig:
    """The recipe's `pretrain:` section."""

    seed: int                 # synth seed of the training scenes (>= 1000) and of the initialisation
    images: int               # synthetic images rendered; the last `val_images` are held out
    val_images: int
    image_size: int           # the letterbox side (the demo's model.input_size)
    embed_dim: int            # the ViT: width (the demo model's feature_channels), blocks, heads, patch
    depth: int
    num_heads: int
    patch_size: int
    num_register_tokens: int
    readout_up: int           # target cells per patch side
    epochs: int
    batch_size: int
    lr: float
    weight_decay: float
    warmup_steps: int

    def validate(self, source: str = "pretrain") -> "PretrainConfig":
        if self.seed < MIN_SEED:
            raise MocaError(f"{source}: seed {self.seed} must be >= {MIN_SEED} (seeds below are the demo's scenes)")
        if not 1 <= self.val_images < self.images:
            raise MocaError(f"{source}: val_images {self.val_images} must be in [1, images={self.images})")
        if self.embed_dim % self.num_heads or (self.embed_dim // self.num_heads) % 4:
            raise MocaError(f"{source}: embed_dim {self.embed_dim} / num_heads {self.num_heads} must be a "
                            f"multiple of 4 (DINOv3's RoPE)")
        if self.image_size % self.patch_size:
            raise MocaError(f"{source}: image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        for key in ("depth", "epochs", "batch_size", "readout_up"):
            if getattr(self, key) < 1:
                raise MocaError(f"{source}: {key} must be >= 1, got {getattr(self, key)}")
        return self


@dataclass
class DemoModelConfig:
    """The recipe's `demo_model:` section."""

    seed: int       # synth seed of the training scenes (>= 1000, never a demo's)
    images: int     # synthetic images over all sources and splits
