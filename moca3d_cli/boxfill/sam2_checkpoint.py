"""An original SAM2 checkpoint (`sam2.1_hiera_{tiny,small,base_plus,large}.pt`, `{"model": state_dict}`)
as a transformers `Sam2Model`.

The architecture is read from the tensor shapes (stage widths and depths, FPN widths,
positional-embedding sizes); the values no shape carries (attention heads, global-attention blocks,
later window sizes) come from the released size those shapes match, or from a config YAML beside the
checkpoint, read as plain data (`yaml.safe_load`, never instantiated: no `sam2` package, no Hydra).
The weights are renamed to transformers' layout in memory, checked strictly both ways.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import yaml

from ..errors import MocaError

# weights of the video model that the image path never uses; the HF image model has no place for them
_VIDEO_ONLY_PREFIXES = ("maskmem_tpos_enc", "no_mem_pos_enc", "no_obj_ptr", "no_obj_embed_spatial",
                        "mask_downsample.", "memory_attention.", "memory_encoder.", "obj_ptr_proj.",
                        "obj_ptr_tpos_proj.")


def shown_keys(keys, limit: int = 6) -> str:
    """Up to `limit` key names for an error line, and how many more there are."""
    keys = list(keys)
    shown = ", ".join(keys[:limit])
    return shown + (f" (+{len(keys) - limit} more)" if len(keys) > limit else "")


@dataclass(frozen=True)
class Sam2Arch:
    """What builds SAM2's image path: Hiera trunk, FPN neck, prompt encoder and mask decoder."""
    blocks_per_stage: tuple[int, ...]
    stage_dims: tuple[int, ...]
    stage_heads: tuple[int, ...]
    global_att_blocks: tuple[int, ...]
    window_spec: tuple[int, ...]
    window_pos_embed_bkg: tuple[int, ...]
    d_model: int                            # FPN width = prompt encoder and mask decoder width
    backbone_channel_list: tuple[int, ...]  # the stage widths, deepest first, as the neck takes them
    q_pool: int = 3
    fpn_top_down_levels: tuple[int, ...] = (2, 3)
    image_size: int = 1024
    dynamic_multimask: bool = False
    stability_delta: float = 0.05
    stability_thresh: float = 0.98

    def hf_config(self):
        """The equivalent transformers `Sam2Config`."""
        from transformers import (
            Sam2Config,
            Sam2HieraDetConfig,
            Sam2MaskDecoderConfig,
            Sam2PromptEncoderConfig,
            Sam2VisionConfig,
        )

        backbone = Sam2HieraDetConfig(
            hidden_size=self.stage_dims[0], num_attention_heads=self.stage_heads[0],
            image_size=[self.image_size, self.image_size], num_query_pool_stages=self.q_pool,
            blocks_per_stage=list(self.blocks_per_stage), embed_dim_per_stage=list(self.stage_dims),
            num_attention_heads_per_stage=list(self.stage_heads), window_size_per_stage=list(self.window_spec),
            global_attention_blocks=list(self.global_att_blocks),
            window_positional_embedding_background_size=list(self.window_pos_embed_bkg))
        stride = 4 * 2 ** np.arange(3)  # patch stride 4, then one q-pool per stage
        vision = Sam2VisionConfig(
            backbone_config=backbone, backbone_channel_list=list(self.backbone_channel_list),
            fpn_hidden_size=self.d_model, fpn_top_down_levels=list(self.fpn_top_down_levels),
            backbone_feature_sizes=[[self.image_size // int(s)] * 2 for s in stride])
        return Sam2Config(
            vision_config=vision,
            prompt_encoder_config=Sam2PromptEncoderConfig(hidden_size=self.d_model, image_size=self.image_size),
            mask_decoder_config=Sam2MaskDecoderConfig(
                hidden_size=self.d_model, dynamic_multimask_via_stability=self.dynamic_multimask,
                dynamic_multimask_stability_delta=self.stability_delta,
                dynamic_multimask_stability_thresh=self.stability_thresh))

    def describe(self) -> str:
        return (f"Hiera stages {list(self.blocks_per_stage)}, widths {list(self.stage_dims)}, "
                f"FPN {self.d_model}")


def _released(embed_dim, num_heads, stages, global_att_blocks, window_spec=(8, 4, 14, 7), bkg=(7, 7)) -> Sam2Arch:
    dims = tuple(embed_dim * 2 ** i for i in range(4))
    return Sam2Arch(blocks_per_stage=stages, stage_dims=dims, stage_heads=tuple(num_heads * 2 ** i for i in range(4)),
                    global_att_blocks=global_att_blocks, window_spec=window_spec, window_pos_embed_bkg=bkg,
                    d_model=256, backbone_channel_list=dims[::-1])


# The packaged sam2.1 (and sam2) configs, whose image paths are the same.
RELEASED_SIZES = {
    "tiny": _released(96, 1, (1, 2, 7, 2), (5, 7, 9)),
    "small": _released(96, 1, (1, 2, 11, 2), (7, 10, 13)),
    "base_plus": _released(112, 2, (2, 3, 16, 3), (12, 16, 20), bkg=(14, 14)),
    "large": _released(144, 2, (2, 6, 36, 4), (23, 33, 43), window_spec=(8, 4, 16, 8)),
}
# sam2's `Hiera.__init__` defaults, which a config may leave out (the packaged b+ config sets none)
_HIERA_DEFAULTS = {"embed_dim": 96, "num_heads": 1, "q_pool": 3, "stages": (2, 3, 16, 3), "dim_mul": 2.0,
                   "head_mul": 2.0, "window_pos_embed_bkg_spatial_size": (14, 14), "window_spec": (8, 4, 14, 7),
                   "global_att_blocks": (12, 16, 20)}
_BLOCK_KEY = re.compile(r"image_encoder\.trunk\.blocks\.(\d+)\.")
_CONV_KEY = re.compile(r"image_encoder\.neck\.convs\.(\d+)\.")
# the values the weights' shapes fix, named as a config names them
_SHAPE_FIELDS = {"blocks_per_stage": "trunk.stages", "stage_dims": "trunk.embed_dim and dim_mul",
                 "window_pos_embed_bkg": "trunk.window_pos_embed_bkg_spatial_size",
                 "window_spec": "trunk.window_spec[0]", "d_model": "neck.d_model",
                 "backbone_channel_list": "neck.backbone_channel_list"}


def _shape_signature(arch: Sam2Arch) -> dict:
    # only the first window size shapes a weight (pos_embed_window); the others only mask attention
    return {f: (arch.window_spec[0] if f == "window_spec" else getattr(arch, f)) for f in _SHAPE_FIELDS}


def _shape(sd: dict, key: str, ckpt_path) -> tuple[int, ...]:
    if key not in sd:
        raise MocaError(f"{ckpt_path}: missing key {key}; not an original SAM2 checkpoint (sam2.1_hiera_*.pt)")
    return tuple(sd[key].shape)


def shape_signature_from_weights(sd: dict, ckpt_path) -> dict:
    """The architecture values that an original SAM2 state dict's tensor shapes fix."""
    n_blocks = 1 + max((int(m.group(1)) for k in sd if (m := _BLOCK_KEY.match(k))), default=0)
    # a block's output width is its attention projection's; a new stage starts where the width changes
    widths = [_shape(sd, f"image_encoder.trunk.blocks.{i}.attn.proj.weight", ckpt_path)[0] for i in range(n_blocks)]
    starts = [i for i in range(n_blocks) if i == 0 or widths[i] != widths[i - 1]]
    n_convs = 1 + max((int(m.group(1)) for k in sd if (m := _CONV_KEY.match(k))), default=0)
    convs = [_shape(sd, f"image_encoder.neck.convs.{i}.conv.weight", ckpt_path) for i in range(n_convs)]
    pos, pos_window = (_shape(sd, f"image_encoder.trunk.{k}", ckpt_path) for k in ("pos_embed", "pos_embed_window"))
    return {"blocks_per_stage": tuple(int(b) for b in np.diff([*starts, n_blocks])),
            "stage_dims": tuple(widths[i] for i in starts), "window_pos_embed_bkg": pos[2:],
            "window_spec": pos_window[2], "d_model": convs[0][0], "backbone_channel_list": tuple(c[1] for c in convs)}


def original_config_path(ckpt_path, config_path=None) -> Path | None:
    """The config YAML of an original checkpoint: explicit, else `<stem>.yaml` beside it, else None."""
    if config_path is not None:
        config_path = Path(config_path)
        if not config_path.is_file():
            raise MocaError(f"{config_path}: SAM2 config not found")
        return config_path
    sibling = Path(ckpt_path).with_suffix(".yaml")
    return sibling if sibling.is_file() else None


def read_original_config(config_path) -> dict:
    """The `model` node of a SAM2 config YAML, as plain data: nothing in it is instantiated."""
    try:
        data = yaml.safe_load(Path(config_path).read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise MocaError(
            f"{config_path}: not a readable SAM2 config ({type(e).__name__}: {e})".replace("\n", " ")) from None
    model = data.get("model") if isinstance(data, dict) else None
    encoder = model.get("image_encoder") if isinstance(model, dict) else None
    if not (isinstance(encoder, dict) and isinstance(encoder.get("trunk"), dict)
            and isinstance(encoder.get("neck"), dict)):
        raise MocaError(f"{config_path}: not a SAM2 model config (no model.image_encoder.trunk and .neck)")
    return model


def _typed(config_path, field: str, value, kind):
    """A config value as the kind asked for (int, float, bool, str, or tuple of ints), or one line naming it."""
    if kind is tuple and isinstance(value, (list, tuple)) and all(type(v) is int for v in value):
        return tuple(value)
    if kind is float and type(value) in (int, float):
        return float(value)
    if kind is not tuple and type(value) is kind:
        return value
    raise MocaError(f"{config_path}: model.{field} is {value!r}, expected "
                    f"{'a list of integers' if kind is tuple else kind.__name__}")


def arch_from_config(model_cfg: dict, config_path) -> Sam2Arch:
    """A SAM2 `model` config node (from `read_original_config`) -> Sam2Arch."""
    def get(node, prefix, key, kind, default):
        return default if node.get(key) is None else _typed(config_path, f"{prefix}{key}", node[key], kind)

    encoder = model_cfg["image_encoder"]
    trunk, neck = encoder["trunk"], encoder["neck"]
    t = {k: get(trunk, "image_encoder.trunk.", k, tuple if isinstance(v, tuple) else type(v), v)
         for k, v in _HIERA_DEFAULTS.items()}
    d_model = get(neck, "image_encoder.neck.", "d_model", int, None)
    channels = get(neck, "image_encoder.neck.", "backbone_channel_list", tuple, None)
    if d_model is None or channels is None:
        raise MocaError(f"{config_path}: model.image_encoder.neck needs d_model and backbone_channel_list")
    # what transformers' Sam2Model hard-codes, as every released config sets it
    fixed = [("image_encoder.", encoder, "scalp", int, 1), ("", model_cfg, "use_high_res_features_in_sam", bool, True),
             ("", model_cfg, "directly_add_no_mem_embed", bool, True),
             ("", model_cfg, "iou_prediction_use_sigmoid", bool, True),
             ("image_encoder.neck.", neck, "fpn_interp_model", str, "nearest")]
    for prefix, node, key, kind, needed in fixed:
        if get(node, prefix, key, kind, needed) != needed:
            raise MocaError(f"{config_path}: model.{prefix}{key} is {node[key]!r}; only {needed!r} "
                            "(as in every released SAM2) is supported")
    extra = model_cfg.get("sam_mask_decoder_extra_args") or {}
    if not isinstance(extra, dict):
        raise MocaError(f"{config_path}: model.sam_mask_decoder_extra_args is {extra!r}, expected a mapping")
    xp = "sam_mask_decoder_extra_args."
    n_stages = len(t["stages"])
    return Sam2Arch(
        blocks_per_stage=t["stages"],
        stage_dims=tuple(int(t["embed_dim"] * t["dim_mul"] ** i) for i in range(n_stages)),
        stage_heads=tuple(int(t["num_heads"] * t["head_mul"] ** i) for i in range(n_stages)),
        global_att_blocks=t["global_att_blocks"], window_spec=t["window_spec"],
        window_pos_embed_bkg=t["window_pos_embed_bkg_spatial_size"], q_pool=t["q_pool"], d_model=d_model,
        backbone_channel_list=channels,
        # FpnNeck without top-down levels uses every level
        fpn_top_down_levels=get(neck, "image_encoder.neck.", "fpn_top_down_levels", tuple,
                                tuple(range(len(channels)))),
        image_size=get(model_cfg, "", "image_size", int, 1024),
        dynamic_multimask=get(extra, xp, "dynamic_multimask_via_stability", bool, False),
        stability_delta=get(extra, xp, "dynamic_multimask_stability_delta", float, 0.05),
        stability_thresh=get(extra, xp, "dynamic_multimask_stability_thresh", float, 0.98))


def infer_architecture(sd: dict, ckpt_path, config_path=None) -> Sam2Arch:
    """An original SAM2 state dict's architecture: its shapes, completed by its config or a released size."""
    weights = shape_signature_from_weights(sd, ckpt_path)
    config_path = original_config_path(ckpt_path, config_path)
    if config_path is not None:
        arch = arch_from_config(read_original_config(config_path), config_path)
        for field, value in _shape_signature(arch).items():
            if value != weights[field]:
                raise MocaError(f"{config_path}: {_SHAPE_FIELDS[field]} give {value}, but the weights in "
                                f"{ckpt_path} have {weights[field]}; pass the config this checkpoint was made with")
        return arch
    for arch in RELEASED_SIZES.values():
        if _shape_signature(arch) == weights:
            return arch
    raise MocaError(f"{ckpt_path}: its weights (Hiera stages {list(weights['blocks_per_stage'])}, widths "
                    f"{list(weights['stage_dims'])}, FPN {weights['d_model']}) are none of the released SAM2 sizes "
                    f"({', '.join(RELEASED_SIZES)}), and attention heads and global-attention blocks are not in "
                    f"the weights: put the config it was made with beside it as "
                    f"{Path(ckpt_path).with_suffix('.yaml').name}, or pass the config file")


# ---------------------------------------------------------------------------------------------
# original <-> Hugging Face names

_HEADS = r"(output_hypernetworks_mlps\.\d+|iou_prediction_head|pred_obj_score_head)"
_HEAD_LAYERS = {"proj_in": "layers.0", "layers.0": "layers.1", "proj_out": "layers.2"}  # SAM2's 3-layer MLPs
_MASK_EMBED = {"conv1": "0", "layer_norm1": "1", "conv2": "3", "layer_norm2": "4", "conv3": "6"}
_TO_ORIGINAL = [  # (pattern, replacement) on a transformers name, all applied in this order
    (r"^no_memory_embedding$", "no_mem_embed"),
    # the HF model keeps two copies of the prompt encoder's random Fourier matrix
    (r"^(shared_image_embedding|prompt_encoder\.shared_embedding)\.positional_embedding$",
     "sam_prompt_encoder.pe_layer.positional_encoding_gaussian_matrix"),
    (r"^vision_encoder\.backbone\.patch_embed\.projection\.", "vision_encoder.backbone.patch_embed.proj."),
    (r"^(vision_encoder\.backbone\.blocks\.\d+)\.layer_norm(\d)\.", r"\1.norm\2."),
    (r"^(vision_encoder\.backbone\.blocks\.\d+\.mlp)\.proj_in\.", r"\1.layers.0."),
    (r"^(vision_encoder\.backbone\.blocks\.\d+\.mlp)\.proj_out\.", r"\1.layers.1."),
    (r"^vision_encoder\.backbone\.", "image_encoder.trunk."),
    (r"^vision_encoder\.neck\.convs\.(\d+)\.", r"image_encoder.neck.convs.\1.conv."),
    (r"^prompt_encoder\.mask_embed\.(\w+)\.", lambda m: f"prompt_encoder.mask_downscaling.{_MASK_EMBED[m[1]]}."),
    (r"^prompt_encoder\.", "sam_prompt_encoder."),
    (r"^(mask_decoder\..*)\.o_proj\.", r"\1.out_proj."),
    (r"^(mask_decoder\.transformer\.layers\.\d+)\.layer_norm(\d)\.", r"\1.norm\2."),
    (r"^(mask_decoder\.transformer\.layers\.\d+\.mlp)\.proj_in\.", r"\1.layers.0."),
    (r"^(mask_decoder\.transformer\.layers\.\d+\.mlp)\.proj_out\.", r"\1.layers.1."),
    (r"^mask_decoder\.transformer\.layer_norm_final_attn\.", "mask_decoder.transformer.norm_final_attn."),
    (r"^mask_decoder\.upscale_conv1\.", "mask_decoder.output_upscaling.0."),
    (r"^mask_decoder\.upscale_layer_norm\.", "mask_decoder.output_upscaling.1."),
    (r"^mask_decoder\.upscale_conv2\.", "mask_decoder.output_upscaling.3."),
    (rf"^(mask_decoder\.{_HEADS})\.(proj_in|layers\.0|proj_out)\.", lambda m: f"{m[1]}.{_HEAD_LAYERS[m[3]]}."),
    (r"^mask_decoder\.", "sam_mask_decoder."),
]
_POINT_EMBED = "prompt_encoder.point_embed.weight"  # one (4, C) matrix; the original keeps 4 (1, C) embeddings


def original_key(hf_key: str) -> str:
    """The original SAM2 name of a transformers `Sam2Model` weight (`prompt_encoder.point_embed` excepted)."""
    for pattern, repl in _TO_ORIGINAL:
        hf_key = re.sub(pattern, repl, hf_key)
    return hf_key


def original_state_dict_from_hf(hf_sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """A transformers `Sam2Model` state dict under the original image-model names and layout."""
    out = {}
    for key, value in hf_sd.items():
        if key == _POINT_EMBED:
            out.update({f"sam_prompt_encoder.point_embeddings.{i}.weight": row for i, row in enumerate(value.split(1))})
        else:
            out[original_key(key)] = value
    return out


def hf_state_dict_from_original(sd: dict[str, torch.Tensor], model: torch.nn.Module, ckpt_path,
                                arch: Sam2Arch) -> dict[str, torch.Tensor]:
    """An original SAM2 state dict under `model`'s (a `Sam2Model`) names, checked strictly: missing,
    unexpected and mis-shaped keys are named in the original layout. Video-model weights are dropped."""
    hf_expected = model.state_dict()
    expected = original_state_dict_from_hf(hf_expected)
    missing = [k for k in expected if k not in sd]
    unexpected = [k for k in sd if k not in expected and not k.startswith(_VIDEO_ONLY_PREFIXES)]
    if missing or unexpected:
        parts = ([f"missing keys {shown_keys(missing)}"] if missing else []) + \
                ([f"unexpected keys {shown_keys(unexpected)}"] if unexpected else [])
        raise MocaError(f"{ckpt_path}: not the SAM2 its shapes describe ({arch.describe()}): {'; '.join(parts)}")
    for k, v in expected.items():
        if tuple(sd[k].shape) != tuple(v.shape):
            raise MocaError(f"{ckpt_path}: key {k} has shape {tuple(sd[k].shape)}, expected {tuple(v.shape)} "
                            f"for the SAM2 its other shapes describe ({arch.describe()})")
    n_points = hf_expected[_POINT_EMBED].shape[0]
    out, used = {}, set()
    for k in hf_expected:
        if k == _POINT_EMBED:
            out[k] = torch.cat([sd[f"sam_prompt_encoder.point_embeddings.{i}.weight"] for i in range(n_points)])
            continue
        name = original_key(k)
        # the HF model's two copies of one original tensor must not share storage (save_pretrained refuses)
        out[k] = sd[name].clone() if name in used else sd[name]
        used.add(name)
    return out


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


def hf_model_from_original(ckpt_path, config_path=None) -> torch.nn.Module:
    """An original SAM2 checkpoint as a transformers `Sam2Model` (float32, CPU, eval)."""
    from transformers import Sam2Model

    sd = read_original_state_dict(ckpt_path)
    arch = infer_architecture(sd, ckpt_path, config_path)
    with torch.device("meta"):  # every tensor comes from the checkpoint: skip the random init it would overwrite
        model = Sam2Model(arch.hf_config())
    model.load_state_dict(hf_state_dict_from_original(sd, model, ckpt_path, arch), strict=True, assign=True)
    return model.float().eval()
