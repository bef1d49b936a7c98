"""`moca3d model-info`: the network's parts and parameter counts, of a checkpoint or of a recipe."""

from __future__ import annotations

from pathlib import Path

from torch import nn

from ..errors import MocaError
from ..model.summary import model_info


def run_model_info(checkpoints: list[Path], overrides: list[str], *, recipe: str | None = None) -> nn.Module:
    """Print the parts of the network of the one checkpoint in `checkpoints`, or of `recipe`'s (default:
    the paper's), with the overrides applied; returns the network."""
    if len(checkpoints) > 1:
        raise MocaError(f"model-info: one checkpoint at a time, got {', '.join(map(str, checkpoints))}")
    return model_info(str(checkpoints[0]) if checkpoints else None, recipe, overrides)
