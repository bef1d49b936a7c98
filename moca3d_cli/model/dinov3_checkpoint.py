"""DINOv3 checkpoints -> a strict DINOv3 ViT: the original facebookresearch/dinov3 `.pth` (the layout the
demo backbone is written in too) into our DINOv3ViT (model/dinov3.py), a Hugging Face directory
(config.json + model.safetensors) into transformers' DINOv3ViTModel (transformers is imported only then).

Both load strictly — every tensor must land somewhere and every weight of the model must come from
the file — and the architecture (width, depth, heads, registers, ffn, biases, layerscale, RoPE base,
patch size) is read from the checkpoint, so any DINOv3 ViT size loads. The DINOv3 entry of
model/backbone_families.py is what uses this module.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import torch

from ..errors import MocaError

HF_WEIGHTS = "model.safetensors"
HF_CONFIG = "config.json"
# Cannot be read from weights: every DINOv3 ViT uses `layernormbf16` = LayerNorm(eps=1e-5).
LAYER_NORM_EPS = 1e-5
_SIZE_NAMES = {384: "s", 768: "b", 1024: "l", 1280: "h", 4096: "7b"}

# Original keys that have no counterpart in transformers and do not change the patch tokens:
# the k-bias mask is applied during conversion, RoPE periods are recomputed from rope_theta, and the
# untied CLS norms (SAT-493M / 7B) only normalise the CLS/register tokens or local training crops.
_DROPPED = re.compile(r"^(blocks\.\d+\.attn\.qkv\.bias_mask|rope_embed\.periods|local_cls_norm\.(weight|bias)|"
                      r"cls_norm\.(weight|bias))$")


def backbone_name(cfg) -> str:
    size = _SIZE_NAMES.get(cfg.hidden_size)
    if size is None:
        return f"dinov3_vit_d{cfg.hidden_size}_l{cfg.num_hidden_layers}_h{cfg.num_attention_heads}_p{cfg.patch_size}"
    plus = "plus" if cfg.use_gated_mlp and size in ("s", "h") else ""
    return f"dinov3_vit{size}{cfg.patch_size}{plus}"


# ---------------------------------------------------------------------------------------------
# Original facebookresearch/dinov3 layout -> transformers


def _block_keys(i: int, ffn: str, qkv_bias: bool, bias_mask: bool, proj_bias: bool, mlp_bias: bool,
                layerscale: bool) -> list[str]:
    p = f"blocks.{i}."
    keys = [p + "norm1.weight", p + "norm1.bias", p + "attn.qkv.weight", p + "attn.proj.weight",
            p + "norm2.weight", p + "norm2.bias"]
    keys += ([p + "attn.qkv.bias"] * qkv_bias + [p + "attn.qkv.bias_mask"] * bias_mask
             + [p + "attn.proj.bias"] * proj_bias)
    keys += [p + "ls1.gamma", p + "ls2.gamma"] * layerscale
    for lin in (("fc1", "fc2") if ffn == "mlp" else ("w1", "w2", "w3")):
        keys += [f"{p}mlp.{lin}.weight"] + [f"{p}mlp.{lin}.bias"] * mlp_bias
    return keys


def original_config(sd: dict, source: str) -> dict:
    """DINOv3ViTConfig kwargs read from an original state dict (heads from the RoPE periods)."""
    def need(key):
        if key not in sd:
            raise MocaError(f"{source}: missing key '{key}' (not a DINOv3 checkpoint in the original layout?)")
        return sd[key]

    dim = need("cls_token").shape[-1]
    periods = need("rope_embed.periods").double()
    head_dim = 4 * periods.numel()  # RoPE uses head_dim/4 periods per axis (x and y, sin and cos)
    if head_dim == 0 or dim % head_dim:
        raise MocaError(f"{source}: key 'rope_embed.periods' has {periods.numel()} entries; "
                        f"head dim {head_dim} does not divide the width {dim}")
    n = periods.numel()
    base = float(periods[-1] ** (n / (n - 1))) if n > 1 else 100.0
    base = float(f"{base:.6g}")
    if not torch.allclose(periods, base ** (torch.arange(n, dtype=torch.float64) / n), rtol=1e-4):
        raise MocaError(f"{source}: key 'rope_embed.periods' is not base**(i/{n}) "
                        f"(RoPE with min/max periods is not supported by transformers' DINOv3ViTModel)")
    depth = 1 + max((int(m.group(1)) for k in sd if (m := re.match(r"blocks\.(\d+)\.", k))), default=-1)
    if depth == 0:
        raise MocaError(f"{source}: no 'blocks.N.*' keys (not a DINOv3 ViT state dict)")
    if "blocks.0.mlp.fc1.weight" in sd:
        ffn, hidden = "mlp", sd["blocks.0.mlp.fc1.weight"].shape[0]
    elif "blocks.0.mlp.w1.weight" in sd:
        ffn, hidden = "swiglu", sd["blocks.0.mlp.w1.weight"].shape[0]
    else:
        raise MocaError(f"{source}: missing key 'blocks.0.mlp.fc1.weight' (or 'blocks.0.mlp.w1.weight' for SwiGLU)")
    patch = need("patch_embed.proj.weight")
    qkv_bias = "blocks.0.attn.qkv.bias" in sd
    bias_mask = "blocks.0.attn.qkv.bias_mask" in sd
    # The original computes qkv.bias * bias_mask; the released models mask the k third to zero.
    key_bias = qkv_bias and (not bias_mask or any(
        bool(sd[f"blocks.{i}.attn.qkv.bias_mask"][dim:2 * dim].any()) for i in range(depth)
        if f"blocks.{i}.attn.qkv.bias_mask" in sd))
    return dict(
        hidden_size=dim, num_hidden_layers=depth, num_attention_heads=dim // head_dim,
        intermediate_size=hidden, use_gated_mlp=ffn == "swiglu", hidden_act="gelu" if ffn == "mlp" else "silu",
        num_register_tokens=sd["storage_tokens"].shape[1] if "storage_tokens" in sd else 0,
        patch_size=patch.shape[-1], num_channels=patch.shape[1], rope_theta=base, layer_norm_eps=LAYER_NORM_EPS,
        query_bias=qkv_bias, key_bias=key_bias, value_bias=qkv_bias,
        proj_bias="blocks.0.attn.proj.bias" in sd,
        mlp_bias=f"blocks.0.mlp.{'fc1' if ffn == 'mlp' else 'w1'}.bias" in sd,
        _layerscale="blocks.0.ls1.gamma" in sd, _bias_mask=bias_mask)


def _check_keys(sd: dict, kw: dict, layerscale: bool, bias_mask: bool, source: str) -> None:
    """The original state dict holds exactly the keys of the ViT its shapes describe (one line otherwise)."""
    dim, depth, ffn = kw["hidden_size"], kw["num_hidden_layers"], "swiglu" if kw["use_gated_mlp"] else "mlp"
    expected = ["cls_token", "mask_token", "patch_embed.proj.weight", "patch_embed.proj.bias", "norm.weight",
                "norm.bias"]
    expected += ["storage_tokens"] * (kw["num_register_tokens"] > 0)
    for i in range(depth):
        expected += _block_keys(i, ffn, kw["query_bias"], bias_mask, kw["proj_bias"], kw["mlp_bias"], layerscale)
    missing = [k for k in expected if k not in sd]
    if missing:
        more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
        raise MocaError(f"{source}: missing key '{missing[0]}'{more}")
    known = set(expected)
    unexpected = [k for k in sd if k not in known and not _DROPPED.match(k)]
    if unexpected:
        more = f" and {len(unexpected) - 1} more" if len(unexpected) > 1 else ""
        raise MocaError(f"{source}: unexpected key '{unexpected[0]}'{more} (not part of a DINOv3 ViT with "
                        f"width {dim}, depth {depth}, ffn {ffn})")


_MLP = {"fc1": "up_proj", "fc2": "down_proj", "w1": "gate_proj", "w2": "up_proj", "w3": "down_proj"}


def _block_tensors(sd: dict, i: int, kw: dict, layerscale: bool, bias_mask: bool):
    """(transformers key, tensor, original key) of block `i`: qkv unpacked, the k bias masked."""
    o, h, dim = f"blocks.{i}.", f"model.layer.{i}.", kw["hidden_size"]
    for n in ("norm1", "norm2"):
        for t in ("weight", "bias"):
            yield f"{h}{n}.{t}", sd[f"{o}{n}.{t}"], f"{o}{n}.{t}"
    for name, w in zip("qkv", sd[o + "attn.qkv.weight"].chunk(3, dim=0), strict=True):
        yield f"{h}attention.{name}_proj.weight", w, o + "attn.qkv.weight"
    if kw["query_bias"]:
        bias = sd[o + "attn.qkv.bias"]
        if bias_mask:
            bias = bias * sd[o + "attn.qkv.bias_mask"]
        qb, kb, vb = bias.chunk(3)
        yield f"{h}attention.q_proj.bias", qb, o + "attn.qkv.bias"
        yield f"{h}attention.v_proj.bias", vb, o + "attn.qkv.bias"
        if kw["key_bias"]:
            yield f"{h}attention.k_proj.bias", kb, o + "attn.qkv.bias"
    yield f"{h}attention.o_proj.weight", sd[o + "attn.proj.weight"], o + "attn.proj.weight"
    if kw["proj_bias"]:
        yield f"{h}attention.o_proj.bias", sd[o + "attn.proj.bias"], o + "attn.proj.bias"
    for n in (1, 2):
        # A checkpoint without layerscale is the same network with a scale of one.
        gamma = sd[f"{o}ls{n}.gamma"] if layerscale else torch.ones(dim)
        yield f"{h}layer_scale{n}.lambda1", gamma, f"{o}ls{n}.gamma"
    for lin in (("w1", "w2", "w3") if kw["use_gated_mlp"] else ("fc1", "fc2")):
        yield f"{h}mlp.{_MLP[lin]}.weight", sd[f"{o}mlp.{lin}.weight"], f"{o}mlp.{lin}.weight"
        if kw["mlp_bias"]:
            yield f"{h}mlp.{_MLP[lin]}.bias", sd[f"{o}mlp.{lin}.bias"], f"{o}mlp.{lin}.bias"


def convert_original(sd: dict, source: str = "checkpoint") -> tuple[dict, dict, dict]:
    """(transformers state dict, config kwargs, {transformers key: original key}) — strict on both sides."""
    kw = original_config(sd, source)
    layerscale, bias_mask = kw.pop("_layerscale"), kw.pop("_bias_mask")
    _check_keys(sd, kw, layerscale, bias_mask, source)
    dim = kw["hidden_size"]
    registers = sd["storage_tokens"] if "storage_tokens" in sd else torch.zeros(1, 0, dim)
    tensors = [("embeddings.cls_token", sd["cls_token"], "cls_token"),
               ("embeddings.mask_token", sd["mask_token"].reshape(1, 1, dim), "mask_token"),
               ("embeddings.register_tokens", registers, "storage_tokens"),
               ("embeddings.patch_embeddings.weight", sd["patch_embed.proj.weight"], "patch_embed.proj.weight"),
               ("embeddings.patch_embeddings.bias", sd["patch_embed.proj.bias"], "patch_embed.proj.bias"),
               ("norm.weight", sd["norm.weight"], "norm.weight"), ("norm.bias", sd["norm.bias"], "norm.bias")]
    for i in range(kw["num_hidden_layers"]):
        tensors += _block_tensors(sd, i, kw, layerscale, bias_mask)
    out = {hf_key: t.float().contiguous() for hf_key, t, _ in tensors}
    return out, kw, {hf_key: orig_key for hf_key, _, orig_key in tensors}


def _build_strict(make, state: dict, origin, source: str):
    """`make()` (a DINOv3 ViT with transformers' key names) holding exactly `state`; no random init.

    `origin(key)` names a transformers key as the checkpoint spells it, for the error messages.
    """
    with torch.device("meta"):
        model = make()
    wanted = model.state_dict()
    missing = [k for k in wanted if k not in state]
    if missing:
        raise MocaError(f"{source}: missing key '{origin(missing[0])}'"
                        + (f" and {len(missing) - 1} more" if len(missing) > 1 else ""))
    unexpected = [k for k in state if k not in wanted]
    if unexpected:
        raise MocaError(f"{source}: unexpected key '{origin(unexpected[0])}'"
                        + (f" and {len(unexpected) - 1} more" if len(unexpected) > 1 else ""))
    for k, t in state.items():
        if tuple(t.shape) != tuple(wanted[k].shape):
            raise MocaError(f"{source}: key '{origin(k)}' has shape {tuple(t.shape)}, the architecture read "
                            f"from the checkpoint needs {tuple(wanted[k].shape)}")
    model.load_state_dict(state, strict=True, assign=True)
    return model.eval()


def _load_original(path: Path):
    # Our own DINOv3 (model/dinov3.py): a .pth never needs transformers' slow import.
    from .dinov3 import DINOv3Config, DINOv3ViT

    try:
        try:
            sd = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except RuntimeError:  # legacy (non-zip) files cannot be memory-mapped
            sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise MocaError(f"{path}: cannot be read as a PyTorch checkpoint ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    if not isinstance(sd, dict) or not all(isinstance(v, torch.Tensor) for v in sd.values()):
        raise MocaError(f"{path}: not a flat state dict of tensors (expected the original DINOv3 .pth layout)")
    state, kw, origin = convert_original(sd, str(path))
    config = DINOv3Config(**kw)
    return _build_strict(lambda: DINOv3ViT(config), state, lambda k: origin.get(k, k), str(path))


def _hf_files(path: Path) -> tuple[Path, Path]:
    directory = path if path.is_dir() else path.parent
    config, weights = directory / HF_CONFIG, directory / HF_WEIGHTS
    for p in (config, weights):
        if not p.is_file():
            raise MocaError(f"{directory}: no {p.name} "
                            f"(a Hugging Face DINOv3 directory has {HF_CONFIG} + {HF_WEIGHTS})")
    return config, weights


def _load_hf(path: Path):
    from safetensors import SafetensorError
    from safetensors.torch import load_file
    from transformers import DINOv3ViTConfig
    from transformers.models.dinov3_vit.modeling_dinov3_vit import DINOv3ViTModel, DINOv3ViTRotaryEmbedding

    config_path, weights = _hf_files(path)
    try:
        raw = json.loads(config_path.read_text())
    except json.JSONDecodeError as exc:
        raise MocaError(f"{config_path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if raw.get("model_type") != "dinov3_vit":
        raise MocaError(f"{config_path} field 'model_type': '{raw.get('model_type')}', expected 'dinov3_vit'")
    config = DINOv3ViTConfig.from_dict(raw)
    try:
        stored = load_file(weights)
    except (SafetensorError, OSError) as exc:
        raise MocaError(f"{weights}: cannot be read as safetensors ({exc})") from None
    # Hub directories name the encoder layers `layer.N.`; transformers 5 nests them under `model.`.
    hub_style = any(k.startswith("layer.") for k in stored)
    state = {("model." + k if k.startswith("layer.") else k): t.float() for k, t in stored.items()}

    def origin(key: str) -> str:
        return key.removeprefix("model.") if hub_style and key.startswith("model.layer.") else key

    model = _build_strict(lambda: DINOv3ViTModel(config), state, origin, str(weights))
    # The RoPE frequencies are a non-persistent buffer, so they are not in any file: build them for real.
    model.rotary_emb = DINOv3ViTRotaryEmbedding(config)
    return model, weights


def _is_hf(path: Path) -> bool:
    return path.is_dir() or path.name in (HF_CONFIG, HF_WEIGHTS)


def load(path: Path) -> tuple[torch.nn.Module, Path, str]:
    """(the ViT, the file its weights came from, the format `huggingface` or `original`): a directory or one
    of its two files is a Hugging Face checkpoint, anything else an original `.pth`."""
    if _is_hf(path):
        model, weights = _load_hf(path)
        return model, weights, "huggingface"
    return _load_original(path), path, "original"


def weights_file(path: Path) -> Path:
    """The file whose sha256 identifies a checkpoint: the .pth itself, or a directory's model.safetensors."""
    return _hf_files(path)[1] if _is_hf(path) else path
