"""`moca3d model-info`: the network's parts and parameter counts, of a checkpoint or of a recipe."""

from __future__ import annotations

from pathlib import Path

from torch import nn

from ..errors import MocaError
from ..model.summary import model_info


def run_model_info(args: list[str], *, recipe: str | None = None) -> nn.Module:
    """`[CKPT] [model.KEY=VALUE ...]` in any order (a path that exists is the checkpoint even when its
    name holds '='): print the parts of the checkpoint's network, or of `recipe`'s (default: the
    paper's), with the overrides applied; returns the network."""
    overrides = [a for a in args if "=" in a and not Path(a).exists()]
    checkpoints = [a for a in args if a not in overrides]
    if len(checkpoints) > 1:
        raise MocaError(f"model-info: one checkpoint at a time, got {', '.join(checkpoints)}")
    return model_info(checkpoints[0] if checkpoints else None, recipe, overrides)
