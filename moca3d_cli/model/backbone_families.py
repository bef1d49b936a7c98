"""The backbone families MoCA3D reads features from: everything about a backbone that is not its weights.

A family says which checkpoint files it loads and how (strictly, the architecture read from the
file), where its patch size and width come from, which tokens MoCA3D reads, and how an image is
normalised for it (mean and std per RGB channel of pixels in [0, 1]: read here and nowhere else, by
cache-features, predict, serve and pretrain-backbone alike). The recipe names one
(`features.backbone_family`, default dinov3) and the feature store records it.

DINOv3 is the one family today. Adding another (DINOv2, SigLIP) is one new `BackboneFamily` in
`FAMILIES`: a `load(path) -> LoadedViT` for its file formats (a module beside dinov3_checkpoint.py),
its `weights_file`, its mean/std (SigLIP: 0.5, 0.5) and its layer; `backbone.Backbone` runs any
`LoadedViT`, and nothing else in the code names a family.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from torch import nn

from ..config.data import DEFAULT_BACKBONE_FAMILY
from ..errors import MocaError
from . import dinov3_checkpoint

FIELD = "features.backbone_family"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class LoadedViT:
    """A loaded checkpoint as `backbone.Backbone` runs it: `model(pixel_values=x).last_hidden_state` is
    (B, num_prefix_tokens + patches, embed_dim), the patches row-major over the (H/p, W/p) grid."""

    model: nn.Module
    name: str                 # e.g. dinov3_vitl16
    weights: Path             # the file whose sha256 identifies the backbone
    source_format: str        # which of the family's file formats it came from
    embed_dim: int
    patch_size: int
    num_prefix_tokens: int    # tokens before the patches (CLS, registers)


@dataclass(frozen=True)
class BackboneFamily:
    name: str
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    layer: str                               # the tokens MoCA3D reads, in words (recorded in the store)
    files: str                               # the checkpoints it loads, in words (for error messages)
    load: Callable[[Path], LoadedViT]
    weights_file: Callable[[Path], Path]


def _load_dinov3(path: Path) -> LoadedViT:
    model, weights, fmt = dinov3_checkpoint.load(path)
    cfg = model.config
    # Width and patch size are the checkpoint's own (patch_embed's kernel, or config.json); the CLS token
    # and the registers come before the patches.
    return LoadedViT(model, dinov3_checkpoint.backbone_name(cfg), weights, fmt, cfg.hidden_size, cfg.patch_size,
                     1 + cfg.num_register_tokens)


DINOV3 = BackboneFamily(
    name="dinov3", mean=IMAGENET_MEAN, std=IMAGENET_STD, layer="last block, final LayerNorm, patch tokens",
    files="a DINOv3 .pth in the original layout (as the demo backbone) or a Hugging Face directory "
          f"({dinov3_checkpoint.HF_CONFIG} + {dinov3_checkpoint.HF_WEIGHTS})",
    load=_load_dinov3, weights_file=dinov3_checkpoint.weights_file)

FAMILIES = {f.name: f for f in (DINOV3,)}
DEFAULT_FAMILY = DEFAULT_BACKBONE_FAMILY
# The recipe's features.backbone_family: the loader rejects any other name, naming the key.


def backbone_family(name: str) -> BackboneFamily:
    if name not in FAMILIES:
        raise MocaError(f"{FIELD} '{name}': unknown backbone family (known: {', '.join(FAMILIES)})")
    return FAMILIES[name]
