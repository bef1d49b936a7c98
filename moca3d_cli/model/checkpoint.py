"""Checkpoints: safetensors with the reference's state-dict names, our config in the metadata.

`load_model` reads our files, the reference's `moca3d.safetensors` and its `torch.save`d state
dicts. A file without our metadata gets its sizes from the tensor shapes and the paper's values
for everything else; keys and shapes are then checked strictly.

A MoCA3D-Cube checkpoint is a MoCA3D one (the same 203 keys) plus the adapter's weights under
`cube.` and its config under the metadata key `moca3d.cube_config`: `load_model` reads the MoCA3D
part of it, `load_cube_model` the whole, `load_network` whichever network the file holds.
"""

from __future__ import annotations

import dataclasses
import errno
import os
import re
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import nn

from ..artifacts.writers import atomic_path, json_text
from ..bounded import JSONError, loads_json
from ..config.model import PAPER_RECIPE, CubeConfig, MoCA3DConfig, paper_config
from ..errors import MocaError
from ..recipe_loader import from_dict, load_sections, to_dict
from .cube import MoCA3DCube
from .moca3d import MoCA3D, build_model

FORMAT_KEY = "moca3d.format"
CONFIG_KEY = "moca3d.model_config"
FORMAT_VERSION = "1"
CUBE_PREFIX = "cube."
CUBE_CONFIG_KEY = "moca3d.cube_config"
_WRAPPER_PREFIXES = ("module.", "_orig_mod.", "model.")


def unwrap(model: nn.Module) -> nn.Module:
    """The network inside DDP / EMA (`.module`) or torch.compile (`._orig_mod`) wrappers."""
    while True:
        inner = getattr(model, "module", None) or getattr(model, "_orig_mod", None)
        if not isinstance(inner, nn.Module):
            return model
        model = inner


def save_checkpoint(path, model: nn.Module, config: MoCA3DConfig | None = None,
                    metadata: Mapping[str, Any] | None = None) -> Path:
    """Write `model`'s state dict to `path` (safetensors) atomically: a temporary sibling, then rename.

    `metadata` values that are not strings are stored as JSON.
    """
    from safetensors.torch import save_file

    net = unwrap(model)
    config = config or getattr(net, "config", None)
    if config is None:
        raise ValueError("save_checkpoint needs the model's MoCA3DConfig")
    meta = {str(k): v if isinstance(v, str) else json_text(v, indent=None) for k, v in (metadata or {}).items()}
    meta.update({FORMAT_KEY: FORMAT_VERSION, CONFIG_KEY: json_text(to_dict(config), indent=None)})
    state = net.state_dict()
    if isinstance(net, MoCA3DCube):
        # MoCA3D's keys unprefixed, as the reference names them; the adapter beside them.
        state = {**net.moca.state_dict(), **{CUBE_PREFIX + k: v for k, v in net.cube.state_dict().items()}}
        meta[CUBE_CONFIG_KEY] = json_text(to_dict(net.cube.config), indent=None)
    state = {k: v.detach().to("cpu").contiguous() for k, v in state.items()}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        try:
            save_file(state, str(tmp), metadata=meta)
        except Exception as exc:
            # safetensors reports a full disk as its own error type: the OSError the CLI shows as one line
            if "os error 28" in str(exc) or "No space left" in str(exc):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path)) from None
            raise
    return path


def read_metadata(path) -> dict[str, str]:
    """The safetensors metadata of a checkpoint ({} for files without any)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return dict(f.metadata() or {})


def _read(path_or_state_dict) -> tuple[dict[str, torch.Tensor], dict[str, str], str]:
    if isinstance(path_or_state_dict, Mapping):
        return _tensors(dict(path_or_state_dict), "state dict"), {}, "state dict"
    path = Path(path_or_state_dict)
    source = str(path)
    if not path.is_file():
        raise MocaError(f"{source}: checkpoint not found (a .safetensors file or a torch.save'd state dict)")
    with open(path, "rb") as fh:
        head = fh.read(2)
    # torch.save writes a zip ("PK") or, in the legacy format, a pickle (0x80); anything else is tried as safetensors.
    if not (head.startswith(b"PK") or head[:1] == b"\x80"):
        from safetensors.torch import load_file
        try:
            return load_file(str(path)), read_metadata(path), source
        except Exception as exc:
            raise MocaError(f"{source}: neither a safetensors file nor a torch.save'd state dict "
                            f"({str(exc).splitlines()[0][:200]})") from None
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise MocaError(f"{source}: not a readable checkpoint ({str(exc).splitlines()[0][:200]})") from None
    if isinstance(obj, Mapping):
        for key in ("state_dict", "model"):
            if isinstance(obj.get(key), Mapping):
                obj = obj[key]
                break
    if not isinstance(obj, Mapping):
        raise MocaError(f"{source}: holds a {type(obj).__name__}, expected a state dict of tensors")
    return _tensors(dict(obj), source), {}, source


def _tensors(state: dict, source: str) -> dict[str, torch.Tensor]:
    bad = [k for k, v in state.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise MocaError(f"{source}: entry '{bad[0]}' is not a tensor; expected a state dict of tensors")
    # DDP ('module.'), torch.compile ('_orig_mod.') and wrapper ('model.') prefixes, as the reference strips them.
    while state and all(any(k.startswith(p) for p in _WRAPPER_PREFIXES) for k in state):
        state = {next(k[len(p):] for p in _WRAPPER_PREFIXES if k.startswith(p)): v for k, v in state.items()}
    return state


def _count_layers(state, prefix: str) -> int:
    idx = {int(m.group(1)) for k in state if (m := re.match(re.escape(prefix) + r"(\d+)\.", k))}
    return max(idx) + 1 if idx else 0


def infer_config(state: Mapping[str, torch.Tensor], source: str = "state dict") -> MoCA3DConfig:
    """Sizes from tensor shapes (channels, d_model, layer counts, FFN, heatmap stages, head);
    the paper's defaults for what shapes cannot tell (heads, dropout, augmentation)."""
    for key in ("conv1x1.weight", "transformer_encoder.layers.0.linear1.weight"):
        if key not in state:
            raise MocaError(f"{source}: missing key '{key}' — not a MoCA3D checkpoint")
    conv = state["conv1x1.weight"]
    cfg = {"d_model": int(conv.shape[0]), "feature_channels": int(conv.shape[1]),
           "encoder_layers": _count_layers(state, "transformer_encoder.layers."),
           "decoder_layers": _count_layers(state, "transformer_decoder.layers."),
           "dim_feedforward": int(state["transformer_encoder.layers.0.linear1.weight"].shape[0])}
    if any(k.startswith("direct_head.") for k in state):
        cfg["head"] = "direct"
        compress = state.get("direct_head.compress.0.weight")
        hidden = state.get("direct_head.mlp.0.weight")
        if compress is not None and hidden is not None:
            cfg["direct_compress_channels"] = int(compress.shape[0])
            cfg["direct_hidden"] = int(hidden.shape[0])
            cfg["direct_roi_size"] = int(round((hidden.shape[1] / compress.shape[0]) ** 0.5))
    else:
        stages = len({m.group(1) for k in state if (m := re.match(r"upsample\.up(\d+)\.", k))})
        paper = paper_config()
        cfg["heatmap_size"] = paper.feature_grid * 2 ** stages if stages else paper.heatmap_size
    return from_dict(MoCA3DConfig, {**to_dict(paper_config()), **cfg}, source)


def _is_released_size(config: MoCA3DConfig) -> bool:
    """The shapes of the paper's network (the released moca3d.safetensors), whose head count is the paper's."""
    paper = paper_config()
    fields = ("head", "feature_channels", "d_model", "encoder_layers", "decoder_layers", "dim_feedforward")
    return all(getattr(config, f) == getattr(paper, f) for f in fields)


def load_model(path_or_state_dict, **config_overrides) -> MoCA3D:
    """A MoCA3D network in eval mode from a checkpoint path or a state dict.

    `config_overrides` replace config fields (e.g. `nhead=4`, `soft_argmax_mask_padding=True`);
    an override that changes a tensor's shape fails the strict key/shape check. The `cube.` keys
    of a MoCA3D-Cube checkpoint are left out (`load_cube_model` reads them).
    """
    state, meta, source = _read(path_or_state_dict)
    return _load_moca({k: v for k, v in state.items() if not k.startswith(CUBE_PREFIX)}, meta, source,
                      config_overrides)


def _recorded_config(meta: dict, key: str, cls, source: str):
    """A config dataclass stored as JSON in the safetensors metadata under `key`."""
    try:
        recorded = loads_json(meta[key], allow_nan=False)
    except JSONError as exc:
        raise MocaError(f"{source}: metadata '{key}' is not valid JSON ({exc.msg})") from None
    return from_dict(cls, recorded, f"{source} metadata")


def _load_moca(state, meta: dict, source: str, config_overrides: dict) -> MoCA3D:
    if CONFIG_KEY in meta:
        config = _recorded_config(meta, CONFIG_KEY, MoCA3DConfig, source)
    else:
        config = infer_config(state, source)
    if config_overrides:
        config = from_dict(MoCA3DConfig, {**to_dict(config), **config_overrides}, f"{source} + overrides")
    if CONFIG_KEY not in meta and "nhead" not in config_overrides and not _is_released_size(config):
        # Tensor shapes do not tell the head count: guessing the paper's 6 for another network runs it with
        # the wrong attention and gives corners pixels off without a word.
        raise MocaError(f"{source}: records no config and is not the released model's size (d_model "
                        f"{config.d_model}, {config.encoder_layers}+{config.decoder_layers} layers), so its "
                        f"attention head count is unknown; pass model.nhead=N")
    config.validate(source)
    model = build_model(config)
    check_state_dict(model, state, source)
    model.load_state_dict(state, strict=True)
    return model.eval()


def has_cube_head(path_or_state_dict) -> bool:
    """Whether a checkpoint holds MoCA3D-Cube adapter weights (`cube.` keys)."""
    if isinstance(path_or_state_dict, Mapping):
        return any(str(k).startswith(CUBE_PREFIX) for k in path_or_state_dict)
    return any(k.startswith(CUBE_PREFIX) for k in _read(path_or_state_dict)[0])


def load_cube_model(path_or_state_dict, **config_overrides) -> MoCA3DCube:
    """MoCA3D with its Cube adapter, in eval mode, from a checkpoint with `cube.` keys.

    `config_overrides` apply to the MoCA3D part, as in `load_model`. A file without the
    adapter's config metadata gets its sizes from the tensor shapes.
    """
    state, meta, source = _read(path_or_state_dict)
    if not any(k.startswith(CUBE_PREFIX) for k in state):
        raise MocaError(f"{source}: no MoCA3D-Cube adapter weights ('{CUBE_PREFIX}' keys); this is a plain "
                        f"MoCA3D checkpoint — train the adapter with `moca3d train --recipe moca3d_cube --init` it")
    return _load_cube(state, meta, source, config_overrides)


def load_network(path_or_state_dict, **config_overrides) -> MoCA3D | MoCA3DCube:
    """Whichever network a checkpoint holds, in eval mode: MoCA3D-Cube where it has `cube.` keys (`load_cube_model`),
    else MoCA3D (`load_model`); the file is read once."""
    state, meta, source = _read(path_or_state_dict)
    if any(k.startswith(CUBE_PREFIX) for k in state):
        return _load_cube(state, meta, source, config_overrides)
    return _load_moca(state, meta, source, config_overrides)


def _load_cube(state, meta: dict, source: str, config_overrides: dict) -> MoCA3DCube:
    cube_state = {k[len(CUBE_PREFIX):]: v for k, v in state.items() if k.startswith(CUBE_PREFIX)}
    moca = _load_moca({k: v for k, v in state.items() if not k.startswith(CUBE_PREFIX)}, meta, source,
                      config_overrides)
    if CUBE_CONFIG_KEY in meta:
        cube_config = _recorded_config(meta, CUBE_CONFIG_KEY, CubeConfig, source)
    else:
        for key in ("roi_reduce.0.weight", "mlp.1.weight"):
            if key not in cube_state:
                raise MocaError(f"{source}: missing key '{CUBE_PREFIX}{key}' — not a MoCA3D-Cube adapter")
        # the recipe's adapter, its widths read from the tensor shapes
        cube_config = dataclasses.replace(load_sections(PAPER_RECIPE, None, {"cube": CubeConfig})["cube"],
                                          roi_channels=int(cube_state["roi_reduce.0.weight"].shape[0]),
                                          hidden=int(cube_state["mlp.1.weight"].shape[0]))
    model = MoCA3DCube(moca, cube_config.validate(source))
    check_state_dict(model.cube, cube_state, f"{source} ({CUBE_PREFIX} keys)")
    model.cube.load_state_dict(cube_state, strict=True)
    return model.eval()


def check_state_dict(model: nn.Module, state: Mapping[str, torch.Tensor], source: str) -> None:
    """MocaError naming the first missing or unexpected key, or the first shape mismatch."""
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    extra = [k for k in state if k not in expected]
    more = lambda items: f" (and {len(items) - 1} more)" if len(items) > 1 else ""  # noqa: E731
    if missing:
        raise MocaError(f"{source}: missing key '{missing[0]}'{more(missing)} for this model config")
    if extra:
        raise MocaError(f"{source}: unexpected key '{extra[0]}'{more(extra)} for this model config")
    for key, ref in expected.items():
        if tuple(state[key].shape) != tuple(ref.shape):
            raise MocaError(f"{source}: key '{key}' has shape {list(state[key].shape)}, "
                            f"the model config expects {list(ref.shape)}")
        # load_state_dict casts whatever it gets: a float weight stored as int32 would load truncated, and
        # move corners by pixels without a word. Any float precision is a float weight; integers stay integers.
        if state[key].is_floating_point() != ref.is_floating_point() or state[key].is_complex() != ref.is_complex():
            raise MocaError(f"{source}: key '{key}' is stored as {str(state[key].dtype).removeprefix('torch.')}, "
                            f"the model's is {str(ref.dtype).removeprefix('torch.')}; not a checkpoint of this model")

