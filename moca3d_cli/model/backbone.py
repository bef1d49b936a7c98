"""The frozen backbone: a checkpoint of one family (model/backbone_families.py) loaded once, then pixels
-> patch-token features. MoCA3D reads the family's layer, patch tokens only: (B, C, H/p, W/p) float32.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from ..artifacts import cached_sha256
from ..devices import resolve_device
from ..errors import MocaError
from .backbone_families import DEFAULT_FAMILY, BackboneFamily, LoadedViT, backbone_family

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def resolve_dtype(name: str, device: torch.device) -> torch.dtype:
    """`auto`: bf16 on CUDA (fp16 where bf16 is missing), bf16 on CPUs with native bf16, else fp32."""
    if name != "auto":
        if name not in DTYPES:
            raise MocaError(f"--dtype '{name}': use one of auto, {', '.join(DTYPES)}")
        return DTYPES[name]
    if device.type == "cuda":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    native = getattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)() or \
        getattr(torch.cpu, "_is_amx_tile_supported", lambda: False)()
    return torch.bfloat16 if native else torch.float32


def dtype_name(dtype: torch.dtype) -> str:
    return next(k for k, v in DTYPES.items() if v == dtype)


class Backbone(nn.Module):
    """A frozen ViT of `family`. `features(pixels)` -> (B, C, H/p, W/p) float32 patch tokens; `pixels` are
    normalised with the family's mean and std (data/images.py `to_model_input`)."""

    def __init__(self, vit: LoadedViT, family: BackboneFamily, checkpoint_sha256: str,
                 dtype: torch.dtype = torch.float32):
        super().__init__()
        self.model = vit.model.requires_grad_(False)
        self.family = family
        self.name = vit.name
        self.checkpoint = vit.weights.resolve()
        self.checkpoint_sha256 = checkpoint_sha256
        self.source_format = vit.source_format
        self.dtype = dtype
        self.embed_dim = vit.embed_dim
        self.patch_size = vit.patch_size
        self.num_prefix_tokens = vit.num_prefix_tokens
        self.train(False)

    def train(self, mode: bool = True):
        # Train mode turns on the RoPE coordinate augmentation and changes the features; a parent
        # module's .train() must never reach the frozen backbone.
        return super().train(False)

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @torch.no_grad()
    def features(self, pixels: torch.Tensor) -> torch.Tensor:
        b, _, h, w = pixels.shape
        if h % self.patch_size or w % self.patch_size:
            raise ValueError(f"input {h}x{w} is not a multiple of the patch size {self.patch_size}")
        pixels = pixels.to(self.device, torch.float32)
        with torch.autocast(self.device.type, dtype=self.dtype, enabled=self.dtype != torch.float32):
            tokens = self.model(pixel_values=pixels).last_hidden_state
        patches = tokens[:, self.num_prefix_tokens:].float()
        return patches.transpose(1, 2).reshape(b, self.embed_dim, h // self.patch_size, w // self.patch_size)


def load_backbone(path: str | Path, device: str | torch.device | None = None, dtype: str = "fp32",
                  family: str = DEFAULT_FAMILY) -> Backbone:
    """A frozen backbone of `family` from any of its checkpoint files (DINOv3: the original `.pth` or a
    Hugging Face directory with config.json + model.safetensors).

    `device` None = CUDA when available, else CPU; `dtype` is the autocast compute dtype
    (fp32, bf16, fp16 or auto); features are always returned as float32.
    """
    path, fam = Path(path), backbone_family(family)
    if not path.exists():
        raise MocaError(f"{path}: backbone checkpoint not found ({fam.files})")
    vit = fam.load(path)
    device = device if isinstance(device, torch.device) else resolve_device(device)
    return Backbone(vit, fam, cached_sha256(vit.weights), resolve_dtype(dtype, device)).to(device)


def checkpoint_file(path: str | Path, family: str = DEFAULT_FAMILY) -> Path:
    """The file whose sha256 identifies a backbone checkpoint (DINOv3: the .pth, or a directory's model.safetensors)."""
    return backbone_family(family).weights_file(Path(path))
