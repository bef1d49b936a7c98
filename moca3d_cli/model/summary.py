"""`moca3d model-info`: the network's parts (state-dict prefixes), their layers and parameter counts."""

from __future__ import annotations

from torch import nn

from ..config.model import PAPER_RECIPE, MoCA3DConfig
from ..console import PlainTable, print_table
from ..errors import MocaError
from ..recipe_loader import load_sections, parse_overrides
from .checkpoint import load_model
from .moca3d import build_model
from .upsample import ResBlock

# Parts shown with their children, as in the paper's module table.
_EXPANDED = ("upsample", "prediction_heads.heads_dict")


def describe(module: nn.Module) -> str:
    """A one-line layer description: leaf layers with their sizes, containers as their leaves."""
    if isinstance(module, nn.Conv2d):
        return f"Conv2d {module.in_channels}→{module.out_channels} k{module.kernel_size[0]}"
    if isinstance(module, nn.Linear):
        return f"Linear {module.in_features}→{module.out_features}"
    if isinstance(module, nn.MultiheadAttention):
        return f"MHA {module.embed_dim}/{module.num_heads}h"
    if isinstance(module, nn.LayerNorm):
        return f"LN({module.normalized_shape[0]})"
    if isinstance(module, nn.BatchNorm2d):
        return f"BN({module.num_features})"
    if isinstance(module, nn.Embedding):
        return f"Embedding({module.num_embeddings}, {module.embedding_dim})"
    if isinstance(module, nn.Upsample):
        return f"Upsample×{module.scale_factor:g} {module.mode}"
    if isinstance(module, ResBlock):
        return f"ResBlock({module.block[0].in_channels})"
    if isinstance(module, nn.Dropout):
        return ""  # no parameters; the rate is in the config
    if isinstance(module, nn.ModuleList) and len(module) and all(type(m) is type(module[0]) for m in module):
        return f"{len(module)} × [{describe(module[0])}]"
    children = list(module.children())
    if not children:
        return type(module).__name__
    parts: list[list] = []
    for text in filter(None, map(describe, children)):
        if parts and parts[-1][0] == text:
            parts[-1][1] += 1
        else:
            parts.append([text, 1])
    return ", ".join(t if n == 1 else f"{t} ×{n}" for t, n in parts)


def _count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def parameter_rows(model: nn.Module) -> list[tuple[str, str, int]]:
    """(state-dict prefix, layers, parameters) per part, children of the expanded parts indented
    by two spaces, then ("total", trainable count, all parameters)."""
    rows: list[tuple[str, str, int]] = []
    for name, p in model.named_parameters(recurse=False):
        rows.append((name, f"scalar gate logit, sigmoid → {p.detach().sigmoid().item():.4f}" if p.ndim == 0
                     else f"Parameter {list(p.shape)}", p.numel()))
    for name, module in model.named_children():
        rows.append((name,
                     describe(module) if not any(e.startswith(name) for e in _EXPANDED) else type(module).__name__,
                     _count(module)))
        for expanded in _EXPANDED:
            if expanded.split(".")[0] != name:
                continue
            parent = model.get_submodule(expanded)
            for child_name, child in parent.named_children():
                if _count(child):
                    rows.append((f"  {expanded}.{child_name}", describe(child), _count(child)))
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    rows.append(("total", f"{trainable:,} trainable", _count(model)))
    return rows


def print_model_info(model: nn.Module, title: str) -> None:
    table = PlainTable(title=title)
    table.add_column("module (state-dict prefix)")
    table.add_column("layers")
    table.add_column("params", justify="right")
    for name, layers, count in parameter_rows(model):
        table.add_row(name, layers, f"{count:,}")
    print_table(table)


def model_info(checkpoint: str | None = None, recipe: str | None = None,
               overrides: list[str] | None = None) -> nn.Module:
    """Print the parts of a checkpoint's network, or of the recipe's `model:` section (default: the
    paper's), with `model.KEY=VALUE` overrides applied; returns the network."""
    if checkpoint is not None:
        if recipe is not None:
            raise MocaError("model-info: give a checkpoint or --recipe, not both (a checkpoint carries its own sizes)")
        over = parse_overrides(overrides)
        if set(over) - {"model"}:
            raise MocaError(f"override '{sorted(set(over) - {'model'})[0]}': model-info reads the section model "
                            f"(e.g. model.nhead=4)")
        model = load_model(checkpoint, **over.get("model", {}))
        source = str(checkpoint)
    else:
        recipe = recipe or PAPER_RECIPE
        model = build_model(load_sections(recipe, overrides, {"model": MoCA3DConfig})["model"])
        source = f"recipe {recipe}"
    cfg = model.config
    print_model_info(model, f"MoCA3D ({cfg.head} head, d_model {cfg.d_model}, "
                            f"{cfg.encoder_layers}+{cfg.decoder_layers} layers, {cfg.feature_channels}-channel "
                            f"features) — {source}")
    return model
