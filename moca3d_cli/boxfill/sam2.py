"""SAM2 for box prompts, from the files users have, run by transformers' `Sam2Model`.

Two formats load into the same `Sam2Predictor`:
- the original `sam2.1_hiera_{tiny,small,base_plus,large}.pt` (`{"model": state_dict}`), its architecture
  read from its tensor shapes and its weights renamed to transformers' layout in memory (sam2_checkpoint.py);
- a Hugging Face folder (`config.json` + `model.safetensors`).

`SAM2ImagePredictor` needs torchvision, which has no CPU build for our torch, so the predictor's
steps are done here: the same preprocessing, one image-encoder pass per image, then all box prompts
of that image through the prompt encoder and mask decoder as one batch, with the predictor's
`multimask_output=False` semantics (including the dynamic multimask fallback when the model's
config enables it), logits upsampled to the original size and thresholded at 0.
"""

from __future__ import annotations

import json
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..devices import resolve_device
from ..errors import MocaError
from .sam2_checkpoint import hf_model_from_original, shown_keys

IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)
LOGIT_CLAMP = 32.0  # the predictor returns low-res logits clamped to ±32
# Prompts of one image are decoded together, up to this many per batch: the decoder repeats the
# image embedding per prompt, so its memory grows with the batch.
DECODE_BATCH = 32
_UPSAMPLE_CHUNK = 16  # masks upsampled to full size this many at a time, to bound memory


@dataclass
class Sam2Image:
    """Encoder output for one image: what every prompt on it reuses."""
    image_embed: torch.Tensor          # (1, C, h, w), no-memory embedding added as `set_image` does
    high_res_feats: list[torch.Tensor]  # [(1, C/8, 4h, 4w), (1, C/4, 2h, 2w)] after conv_s0/conv_s1
    orig_hw: tuple[int, int]


@dataclass
class Sam2Masks:
    masks: torch.Tensor            # (N, H, W) bool, original image size
    low_res_masks: torch.Tensor    # (N, 256, 256) logits clamped to ±32
    iou_predictions: torch.Tensor  # (N,)


def preprocess(image_rgb: np.ndarray, size: int = 1024) -> torch.Tensor:
    """uint8 RGB (H, W, 3) -> (1, 3, size, size) float32, as SAM2Transforms (aspect ratio not kept)."""
    if image_rgb.dtype != np.uint8 or image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
        raise ValueError(f"expected an RGB uint8 image (H, W, 3), got {image_rgb.dtype} {image_rgb.shape}")
    x = torch.from_numpy(np.ascontiguousarray(image_rgb)).permute(2, 0, 1).float().div(255.0)
    x = F.interpolate(x[None], size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    mean = torch.tensor(IMAGE_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGE_STD).view(1, 3, 1, 1)
    return (x - mean) / std


def boxes_to_input(boxes_px: torch.Tensor, orig_hw: tuple[int, int], size: int) -> torch.Tensor:
    """x1,y1,x2,y2 original pixels (N, 4) -> corner points (N, 2, 2) in the square model input."""
    h, w = orig_hw
    coords = boxes_px.reshape(-1, 2, 2).clone()
    coords[..., 0] = coords[..., 0] / w
    coords[..., 1] = coords[..., 1] / h
    return coords * size


class Sam2Predictor:
    """Box-prompted SAM2 (a transformers `Sam2Model`) on one image at a time; the boxes of one image are
    the model's `point_batch` dimension."""

    def __init__(self, model: torch.nn.Module, device: torch.device):
        self.model = model.to(device).eval()
        self.device = device
        self.image_size = int(model.config.prompt_encoder_config.image_size)

    @property
    def dynamic_multimask(self) -> bool:
        return bool(self.model.mask_decoder.dynamic_multimask_via_stability)

    @dynamic_multimask.setter
    def dynamic_multimask(self, value: bool) -> None:
        self.model.mask_decoder.dynamic_multimask_via_stability = bool(value)

    @torch.inference_mode()
    def set_image(self, image_rgb: np.ndarray) -> Sam2Image:
        pixels = preprocess(image_rgb, self.image_size).to(self.device)
        feats = self.model.get_image_embeddings(pixels)
        return Sam2Image(feats[-1], list(feats[:-1]), (int(image_rgb.shape[0]), int(image_rgb.shape[1])))

    def _decode(self, image: Sam2Image, coords: torch.Tensor):
        out = self.model(image_embeddings=[*image.high_res_feats, image.image_embed],
                         input_boxes=coords.reshape(1, -1, 4), multimask_output=False)
        return out.pred_masks[0], out.iou_scores[0]  # (N, 1, h, w), (N, 1)

    @torch.inference_mode()
    def predict_boxes(self, image: Sam2Image, boxes_px) -> Sam2Masks:
        """Boxes (N, 4) x1,y1,x2,y2 in original pixels, decoded in batches of up to DECODE_BATCH."""
        boxes = torch.as_tensor(np.asarray(boxes_px, dtype=np.float32).reshape(-1, 4), device=self.device)
        if boxes.shape[0] == 0:
            h, w, lo = *image.orig_hw, self.image_size // 4
            return Sam2Masks(torch.zeros(0, h, w, dtype=torch.bool), torch.zeros(0, lo, lo), torch.zeros(0))
        coords = boxes_to_input(boxes, image.orig_hw, self.image_size)
        decoded = [self._decode(image, chunk) for chunk in coords.split(DECODE_BATCH)]
        low_res = torch.cat([d[0] for d in decoded])  # (N, 1, h, w)
        iou = torch.cat([d[1] for d in decoded])      # (N, 1)
        masks = torch.cat([F.interpolate(chunk.float(), image.orig_hw, mode="bilinear", align_corners=False) > 0
                           for chunk in low_res.split(_UPSAMPLE_CHUNK)])
        return Sam2Masks(masks[:, 0].cpu(), low_res[:, 0].clamp(-LOGIT_CLAMP, LOGIT_CLAMP).cpu(), iou[:, 0].cpu())

    def __call__(self, image_rgb: np.ndarray, boxes_px) -> Sam2Masks:
        return self.predict_boxes(self.set_image(image_rgb), boxes_px)


def load_sam2(path, device=None, config_path=None, dynamic_multimask: bool | None = None) -> Sam2Predictor:
    """An original `.pt` or a Hugging Face folder -> Sam2Predictor in eval mode.

    `config_path`: an original checkpoint's config YAML when it is not `<stem>.yaml` beside it (only
    needed for architectures other than the four released sizes). `dynamic_multimask` None keeps what
    the config says (an original checkpoint without a config: off, as the reference's box fill builds
    the packaged configs with `apply_postprocessing=False`; HF configs: on); True/False overrides it.
    """
    path = Path(path)
    device = resolve_device(device) if not isinstance(device, torch.device) else device
    if path.is_file() and path.suffix == ".safetensors" and (path.parent / "config.json").is_file():
        path = path.parent
    if path.is_dir():
        model = _load_hf(path)
    elif path.is_file():
        model = hf_model_from_original(path, config_path)
    else:
        raise MocaError(f"{path}: SAM2 checkpoint not found (give an original sam2.1_hiera_*.pt file "
                        "or a Hugging Face folder with config.json and model.safetensors)")
    predictor = Sam2Predictor(model, device)
    if dynamic_multimask is not None:
        predictor.dynamic_multimask = dynamic_multimask
    return predictor


@contextmanager
def _transformers_silent():
    """transformers prints a load report and progress bars; our errors name the keys instead."""
    from transformers.utils import logging as hf_logging

    verbosity, bars = hf_logging.get_verbosity(), hf_logging.is_progress_bar_enabled()
    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()
    try:
        yield
    finally:
        hf_logging.set_verbosity(verbosity)
        if bars:
            hf_logging.enable_progress_bar()


def _load_hf(directory: Path) -> torch.nn.Module:
    from transformers import Sam2Config, Sam2Model

    config_file, weights = directory / "config.json", directory / "model.safetensors"
    for f in (config_file, weights):
        if not f.is_file():
            raise MocaError(f"{f}: missing; a Hugging Face SAM2 folder needs config.json and model.safetensors")
    try:
        model_type = json.loads(config_file.read_text()).get("model_type")
    except (OSError, ValueError, AttributeError) as e:
        raise MocaError(f"{config_file}: not a readable JSON config ({type(e).__name__})") from None
    if model_type != Sam2Config.model_type:
        raise MocaError(f"{config_file}: model_type is {model_type!r}, "
                        "expected 'sam2' (a transformers Sam2Model folder)")
    try:
        with _transformers_silent():
            # mismatched shapes are reported below by name rather than raised
            model, info = Sam2Model.from_pretrained(directory, output_loading_info=True, dtype=torch.float32,
                                                    ignore_mismatched_sizes=True)
    except Exception as e:  # transformers raises OSError/ValueError/RuntimeError/SafetensorError for bad files
        raise MocaError(
            f"{directory}: cannot load the SAM2 model ({type(e).__name__}: {e})".replace("\n", " ")) from None
    problems = [f"{what} {shown_keys(k if isinstance(k, str) else k[0] for k in info[key])}" for key, what in
                (("missing_keys", "missing keys"), ("unexpected_keys", "unexpected keys"),
                 ("mismatched_keys", "keys with wrong shapes")) if info.get(key)]
    if problems:
        raise MocaError(f"{weights}: does not match {config_file.name}: {'; '.join(problems)}")
    return model
