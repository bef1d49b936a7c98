"""SAM2 for box prompts, from the files users have.

Two formats load into the same `Sam2Predictor`:
- the original `sam2.1_hiera_{tiny,small,base_plus,large}.pt` (`{"model": state_dict}`), built
  with the `sam2` package from a Hydra config (`<stem>.yaml` beside it, an explicit file, or the
  packaged config the file name points to);
- a Hugging Face folder (`config.json` + `model.safetensors`), built with transformers `Sam2Model`.

`SAM2ImagePredictor` needs torchvision, which has no CPU build for our torch, so the predictor's
steps are done here: the same preprocessing, one image-encoder pass per image, then all box prompts
of that image through the prompt encoder and mask decoder as one batch, with the predictor's
`multimask_output=False` semantics (including the dynamic multimask fallback when the model's
config enables it), logits upsampled to the original size and thresholded at 0.
`sam2`/hydra are imported only when an original checkpoint is loaded.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..devices import resolve_device
from ..errors import MocaError

IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)
LOGIT_CLAMP = 32.0  # the predictor returns low-res logits clamped to ±32
# Prompts of one image are decoded together, up to this many per batch: the decoder repeats the
# image embedding per prompt, so a Hiera-L batch of 32 already takes ~0.9 GiB more on CPU.
DECODE_BATCH = 32
_UPSAMPLE_CHUNK = 16  # masks upsampled to full size this many at a time, to bound memory

# official file names (sam2.1_hiera_large.pt) and the config names (sam2.1_hiera_l.yaml)
_SIZE_CODES = {"tiny": "t", "small": "s", "base_plus": "b+", "large": "l", "t": "t", "s": "s", "b+": "b+", "l": "l"}
_NAME_RE = re.compile(r"(sam2(?:\.1)?)_hiera_(tiny|small|base_plus|large|b\+|t|s|l)(?![a-z])")
# weights of the video model that the image path never uses; the HF image model has no place for them
_VIDEO_ONLY_PREFIXES = ("maskmem_tpos_enc", "no_mem_pos_enc", "no_obj_ptr", "no_obj_embed_spatial",
                        "mask_downsample.", "memory_attention.", "memory_encoder.", "obj_ptr_proj.",
                        "obj_ptr_tpos_proj.")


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
    """Box-prompted SAM2 on one image at a time; subclasses wrap one implementation."""

    def __init__(self, model: torch.nn.Module, device: torch.device, image_size: int):
        self.model = model.to(device).eval()
        self.device = device
        self.image_size = image_size

    @property
    def dynamic_multimask(self) -> bool:
        return bool(self._mask_decoder.dynamic_multimask_via_stability)

    @dynamic_multimask.setter
    def dynamic_multimask(self, value: bool) -> None:
        self._mask_decoder.dynamic_multimask_via_stability = bool(value)

    @torch.inference_mode()
    def set_image(self, image_rgb: np.ndarray) -> Sam2Image:
        pixels = preprocess(image_rgb, self.image_size).to(self.device)
        embed, high_res = self._encode(pixels)
        return Sam2Image(embed, high_res, (int(image_rgb.shape[0]), int(image_rgb.shape[1])))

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


class OriginalSam2(Sam2Predictor):
    """`sam2.modeling.sam2_base.SAM2Base`, run as SAM2ImagePredictor runs it."""

    @property
    def _mask_decoder(self):
        return self.model.sam_mask_decoder

    def _encode(self, pixels):
        backbone_out = self.model.forward_image(pixels)
        _, vision_feats, _, feat_sizes = self.model._prepare_backbone_features(backbone_out)
        if self.model.directly_add_no_mem_embed:
            vision_feats[-1] = vision_feats[-1] + self.model.no_mem_embed
        feats = [f.permute(1, 2, 0).reshape(1, -1, *hw) for f, hw in zip(vision_feats, feat_sizes, strict=True)]
        return feats[-1], feats[:-1]

    def _decode(self, image, coords):
        n = coords.shape[0]
        labels = torch.tensor([[2, 3]], dtype=torch.int, device=coords.device).repeat(n, 1)  # box corners
        sparse, dense = self.model.sam_prompt_encoder(points=(coords, labels), boxes=None, masks=None)
        low_res, iou, _, _ = self.model.sam_mask_decoder(
            image_embeddings=image.image_embed, image_pe=self.model.sam_prompt_encoder.get_dense_pe(),
            sparse_prompt_embeddings=sparse, dense_prompt_embeddings=dense, multimask_output=False,
            repeat_image=n > 1, high_res_features=image.high_res_feats)
        return low_res, iou


class HFSam2(Sam2Predictor):
    """transformers `Sam2Model`; the boxes of one image are its `point_batch` dimension."""

    @property
    def _mask_decoder(self):
        return self.model.mask_decoder

    def _encode(self, pixels):
        feats = self.model.get_image_embeddings(pixels)
        return feats[-1], list(feats[:-1])

    def _decode(self, image, coords):
        out = self.model(image_embeddings=[*image.high_res_feats, image.image_embed],
                         input_boxes=coords.reshape(1, -1, 4), multimask_output=False)
        return out.pred_masks[0], out.iou_scores[0]  # (N, 1, h, w), (N, 1)


# ---------------------------------------------------------------------------------------------
# loading

def _names(keys, limit: int = 6) -> str:
    keys = list(keys)
    shown = ", ".join(keys[:limit])
    return shown + (f" (+{len(keys) - limit} more)" if len(keys) > limit else "")


def load_sam2(path, device=None, config_path=None, dynamic_multimask: bool | None = None) -> Sam2Predictor:
    """An original `.pt` or a Hugging Face folder -> Sam2Predictor in eval mode.

    `dynamic_multimask` None keeps what the checkpoint's config says (the packaged configs: off, as
    the reference's box fill builds them with `apply_postprocessing=False`; `build_sam2`'s default
    and HF configs: on); True/False overrides it.
    """
    path = Path(path)
    device = resolve_device(device) if not isinstance(device, torch.device) else device
    if path.is_file() and path.suffix == ".safetensors" and (path.parent / "config.json").is_file():
        path = path.parent
    if path.is_dir():
        predictor = _load_hf(path, device)
    elif path.is_file():
        predictor = _load_original(path, device, config_path)
    else:
        raise MocaError(f"{path}: SAM2 checkpoint not found (give an original sam2.1_hiera_*.pt file "
                        "or a Hugging Face folder with config.json and model.safetensors)")
    if dynamic_multimask is not None:
        predictor.dynamic_multimask = dynamic_multimask
    return predictor


def _require_sam2(ckpt_path) -> None:
    try:
        import hydra  # noqa: F401
        import sam2  # noqa: F401  (also initialises hydra's config search path)
    except ImportError as e:
        raise MocaError(f"{ckpt_path}: original SAM2 checkpoints need the sam2 package ({e.name} is missing): "
                        "pip install 'moca3d-cli[sam2]' && SAM2_BUILD_CUDA=0 pip install --no-build-isolation "
                        "--no-deps sam2==1.1.0, or convert it to a Hugging Face folder elsewhere") from None


def original_config_path(ckpt_path, config_path=None) -> Path:
    """The Hydra config of an original checkpoint: explicit, `<stem>.yaml` beside it, or by name."""
    ckpt_path = Path(ckpt_path)
    if config_path is not None:
        config_path = Path(config_path)
        if not config_path.is_file():
            raise MocaError(f"{config_path}: SAM2 config not found")
        return config_path
    sibling = ckpt_path.with_suffix(".yaml")
    if sibling.is_file():
        return sibling
    match = _NAME_RE.search(ckpt_path.name)
    if match is None:
        raise MocaError(f"{ckpt_path}: cannot tell which SAM2 config it needs; put its config beside it "
                        f"as {sibling.name}, pass the config file, or keep the official name "
                        "(sam2.1_hiera_tiny|small|base_plus|large.pt)")
    _require_sam2(ckpt_path)
    import sam2

    version, size = match.group(1), _SIZE_CODES[match.group(2)]
    packaged = Path(sam2.__file__).parent / "configs" / version / f"{version}_hiera_{size}.yaml"
    if not packaged.is_file():
        raise MocaError(f"{ckpt_path}: the sam2 package has no config {packaged.name}; pass the config file")
    return packaged


def read_original_config(config_path):
    """The `model` node of a composed SAM2 Hydra config (packaged or written by Hydra), resolved."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException
    from yaml import YAMLError

    try:
        cfg = OmegaConf.load(config_path)
        OmegaConf.resolve(cfg)
    except (OSError, YAMLError, OmegaConfBaseException) as e:
        raise MocaError(
            f"{config_path}: not a readable SAM2 config ({type(e).__name__}: {e})".replace("\n", " ")) from None
    model = cfg.get("model") if hasattr(cfg, "get") else None
    if model is None or "image_encoder" not in model:
        raise MocaError(f"{config_path}: not a composed SAM2 config (no model.image_encoder)")
    return model


def build_original_model(config_path) -> torch.nn.Module:
    """SAM2Base from a config, with its default (random) init."""
    from hydra.errors import HydraException
    from hydra.utils import instantiate

    cfg = read_original_config(config_path)
    try:
        return instantiate(cfg, _recursive_=True)
    except (HydraException, TypeError, ValueError, ImportError) as e:
        raise MocaError(
            f"{config_path}: cannot build SAM2 from it ({type(e).__name__}: {e})".replace("\n", " ")) from None


def read_original_state_dict(ckpt_path) -> dict[str, torch.Tensor]:
    """`{"model": state_dict}` (the official layout) or a bare state dict."""
    try:
        obj = torch.load(ckpt_path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises many types (pickle, zip, runtime) for a bad file
        raise MocaError(f"{ckpt_path}: not a readable PyTorch checkpoint ({type(e).__name__}); "
                        "expected an original SAM2 file such as sam2.1_hiera_large.pt") from None
    sd = obj.get("model", obj) if isinstance(obj, dict) else None
    if not isinstance(sd, dict) or not sd or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise MocaError(f"{ckpt_path}: not a SAM2 checkpoint (expected {{'model': state_dict}} of tensors)")
    return sd


def check_state_dict(ckpt_path, model: torch.nn.Module, sd: dict, config_path) -> None:
    """Strict loading with an error that names the keys, instead of torch's multi-line dump."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected]
    if missing or unexpected:
        parts = ([f"missing keys {_names(missing)}"] if missing else []) + \
                ([f"unexpected keys {_names(unexpected)}"] if unexpected else [])
        raise MocaError(f"{ckpt_path}: does not match the SAM2 config {config_path}: {'; '.join(parts)}; "
                        "pass the config this checkpoint was made with")
    for k, v in expected.items():
        if tuple(sd[k].shape) != tuple(v.shape):
            raise MocaError(f"{ckpt_path}: key {k} has shape {tuple(sd[k].shape)}, the SAM2 config {config_path} "
                            f"expects {tuple(v.shape)}; pass the config this checkpoint was made with")


def _load_original(ckpt_path: Path, device: torch.device, config_path=None) -> OriginalSam2:
    _require_sam2(ckpt_path)
    sd = read_original_state_dict(ckpt_path)
    config_path = original_config_path(ckpt_path, config_path)
    model = build_original_model(config_path)
    check_state_dict(ckpt_path, model, sd, config_path)
    model.load_state_dict(sd, strict=True)
    return OriginalSam2(model, device, int(model.image_size))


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


def _load_hf(directory: Path, device: torch.device) -> HFSam2:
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
    problems = [f"{what} {_names(k if isinstance(k, str) else k[0] for k in info[key])}" for key, what in
                (("missing_keys", "missing keys"), ("unexpected_keys", "unexpected keys"),
                 ("mismatched_keys", "keys with wrong shapes")) if info.get(key)]
    if problems:
        raise MocaError(f"{weights}: does not match {config_file.name}: {'; '.join(problems)}")
    image_size = int(model.config.prompt_encoder_config.image_size)
    return HFSam2(model, device, image_size)


# ---------------------------------------------------------------------------------------------
# original -> Hugging Face

def hf_config_from_original(model_cfg):
    """transformers `Sam2Config` equivalent to a SAM2 Hydra `model` config (image path only)."""
    import inspect

    from sam2.modeling.backbones.hieradet import Hiera
    from transformers import (
        Sam2Config,
        Sam2HieraDetConfig,
        Sam2MaskDecoderConfig,
        Sam2PromptEncoderConfig,
        Sam2VisionConfig,
    )

    defaults = {k: p.default for k, p in inspect.signature(Hiera.__init__).parameters.items()
                if p.default is not inspect.Parameter.empty}
    trunk = {**defaults, **{k: v for k, v in model_cfg.image_encoder.trunk.items() if k != "_target_"}}
    neck = model_cfg.image_encoder.neck
    if model_cfg.image_encoder.get("scalp", 1) != 1 or not model_cfg.get("use_high_res_features_in_sam", False):
        raise MocaError("only SAM2 configs with scalp 1 and high-res features (all released ones) convert to HF")
    stages = len(trunk["stages"])
    d = int(neck.d_model)
    image_size = int(model_cfg.get("image_size", 1024))
    extra = model_cfg.get("sam_mask_decoder_extra_args") or {}
    backbone = Sam2HieraDetConfig(
        hidden_size=int(trunk["embed_dim"]), num_attention_heads=int(trunk["num_heads"]),
        image_size=[image_size, image_size], query_stride=list(trunk["q_stride"]),
        num_query_pool_stages=int(trunk["q_pool"]), blocks_per_stage=list(trunk["stages"]),
        embed_dim_per_stage=[int(trunk["embed_dim"] * trunk["dim_mul"] ** i) for i in range(stages)],
        num_attention_heads_per_stage=[int(trunk["num_heads"] * trunk["head_mul"] ** i) for i in range(stages)],
        window_size_per_stage=list(trunk["window_spec"]), global_attention_blocks=list(trunk["global_att_blocks"]),
        window_positional_embedding_background_size=list(trunk["window_pos_embed_bkg_spatial_size"]))
    stride = 4 * 2 ** np.arange(3)  # patch stride 4, then one q-pool per stage
    vision = Sam2VisionConfig(
        backbone_config=backbone, backbone_channel_list=list(neck.backbone_channel_list), fpn_hidden_size=d,
        fpn_top_down_levels=list(neck.get("fpn_top_down_levels", [2, 3])),
        backbone_feature_sizes=[[image_size // int(s)] * 2 for s in stride])
    return Sam2Config(
        vision_config=vision, prompt_encoder_config=Sam2PromptEncoderConfig(hidden_size=d, image_size=image_size),
        mask_decoder_config=Sam2MaskDecoderConfig(
            hidden_size=d,
            dynamic_multimask_via_stability=bool(extra.get("dynamic_multimask_via_stability", False)),
            dynamic_multimask_stability_delta=float(extra.get("dynamic_multimask_stability_delta", 0.05)),
            dynamic_multimask_stability_thresh=float(extra.get("dynamic_multimask_stability_thresh", 0.98))))


_BLOCK_RULES = [  # inside backbone blocks
    (r"\.norm(\d)\.", r".layer_norm\1."), (r"\.mlp\.layers\.0\.", ".mlp.proj_in."),
    (r"\.mlp\.layers\.1\.", ".mlp.proj_out.")]
_DECODER_RULES = [
    (r"\.out_proj\.", ".o_proj."), (r"(layers\.\d+)\.norm(\d)\.", r"\1.layer_norm\2."),
    (r"(transformer\.layers\.\d+\.mlp)\.layers\.0\.", r"\1.proj_in."),
    (r"(transformer\.layers\.\d+\.mlp)\.layers\.1\.", r"\1.proj_out."),
    (r"\.norm_final_attn\.", ".layer_norm_final_attn."),
    (r"output_upscaling\.0\.", "upscale_conv1."), (r"output_upscaling\.1\.", "upscale_layer_norm."),
    (r"output_upscaling\.3\.", "upscale_conv2."),
    (r"((?:output_hypernetworks_mlps\.\d+|iou_prediction_head|pred_obj_score_head))\.layers\.0\.", r"\1.proj_in."),
    (r"((?:output_hypernetworks_mlps\.\d+|iou_prediction_head|pred_obj_score_head))\.layers\.1\.", r"\1.layers.0."),
    (r"((?:output_hypernetworks_mlps\.\d+|iou_prediction_head|pred_obj_score_head))\.layers\.2\.", r"\1.proj_out."),
]
_MASK_EMBED = {"0": "conv1", "1": "layer_norm1", "3": "conv2", "4": "layer_norm2", "6": "conv3"}


def hf_state_dict_from_original(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename an original SAM2 state dict to transformers `Sam2Model` names (video weights dropped)."""
    out: dict[str, torch.Tensor] = {}
    points: dict[int, torch.Tensor] = {}
    for key, value in sd.items():
        if key.startswith(_VIDEO_ONLY_PREFIXES):
            continue
        new = None
        if key == "no_mem_embed":
            new = "no_memory_embedding"
        elif key.startswith("image_encoder.trunk."):
            new = "vision_encoder.backbone." + key[len("image_encoder.trunk."):]
            new = new.replace("patch_embed.proj.", "patch_embed.projection.")
            if ".blocks." in new:
                for pattern, repl in _BLOCK_RULES:
                    new = re.sub(pattern, repl, new)
        elif key.startswith("image_encoder.neck.convs."):
            new = re.sub(r"^image_encoder\.neck\.convs\.(\d+)\.conv\.", r"vision_encoder.neck.convs.\1.", key)
        elif key.startswith("sam_prompt_encoder."):
            rest = key[len("sam_prompt_encoder."):]
            if rest == "pe_layer.positional_encoding_gaussian_matrix":
                out["prompt_encoder.shared_embedding.positional_embedding"] = value
                new = "shared_image_embedding.positional_embedding"  # the model keeps a second copy
            elif (m := re.fullmatch(r"point_embeddings\.(\d+)\.weight", rest)):
                points[int(m.group(1))] = value
                continue
            elif (m := re.fullmatch(r"mask_downscaling\.(\d+)\.(\w+)", rest)):
                new = f"prompt_encoder.mask_embed.{_MASK_EMBED[m.group(1)]}.{m.group(2)}"
            else:
                new = "prompt_encoder." + rest
        elif key.startswith("sam_mask_decoder."):
            new = "mask_decoder." + key[len("sam_mask_decoder."):]
            for pattern, repl in _DECODER_RULES:
                new = re.sub(pattern, repl, new)
        if new is None:
            raise MocaError(f"SAM2 state dict key {key}: no Hugging Face equivalent (not an image-model weight)")
        out[new] = value
    if points:
        out["prompt_encoder.point_embed.weight"] = torch.cat([points[i] for i in sorted(points)], dim=0)
    return out


def convert_to_hf(ckpt_path, out_dir, config_path=None) -> Path:
    """Write an original SAM2 checkpoint as a Hugging Face folder that `Sam2Model.from_pretrained` loads.

    Written to a temporary sibling and renamed, so an interrupted conversion leaves no folder that
    looks complete.
    """
    from transformers import Sam2Model

    ckpt_path, out_dir = Path(ckpt_path), Path(out_dir)
    if out_dir.exists():
        raise MocaError(f"{out_dir}: already exists; choose another output folder")
    _require_sam2(ckpt_path)
    sd = read_original_state_dict(ckpt_path)
    config_path = original_config_path(ckpt_path, config_path)
    check_state_dict(ckpt_path, build_original_model(config_path), sd, config_path)
    model = Sam2Model(hf_config_from_original(read_original_config(config_path)))
    hf_sd = hf_state_dict_from_original(sd)
    expected = model.state_dict()
    missing = [k for k in expected if k not in hf_sd]
    unexpected = [k for k in hf_sd if k not in expected]
    if missing or unexpected:
        raise MocaError(f"{ckpt_path}: conversion to Hugging Face left missing keys {_names(missing)} "
                        f"and unexpected keys {_names(unexpected)}")
    model.load_state_dict(hf_sd, strict=True)
    tmp = out_dir.with_name(f".{out_dir.name}.tmp-{os.getpid()}")
    try:
        with _transformers_silent():
            model.save_pretrained(tmp)
        tmp.rename(out_dir)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out_dir
