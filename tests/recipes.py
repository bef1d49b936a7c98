"""Configs for tests, read from the recipes (the code holds no recipe values): `model_config(**SMALL)`
is the paper's `model:` section with the given keys changed."""

import dataclasses

from moca3d_cli.config.model import MoCA3DConfig
from moca3d_cli.config.train import LossConfig
from moca3d_cli.recipe_loader import load_sections


def section(name: str, cls: type, recipe: str = "omni3d_paper", **changes):
    """A recipe section as its dataclass, with `changes` replacing fields."""
    return dataclasses.replace(load_sections(recipe, None, {name: cls})[name], **changes)


def model_config(**changes) -> MoCA3DConfig:
    return section("model", MoCA3DConfig, **changes)


def letterbox_px(recipe: str = "omni3d_paper") -> int:
    """The recipe's letterbox side (model.input_size): what prepare, cache-features and the network share."""
    return section("model", MoCA3DConfig, recipe).input_size


def loss_config(**changes) -> LossConfig:
    return section("loss", LossConfig, **changes)


def eval_config(**changes):
    """The recipe's `eval:` section without loader processes (test splits are a few dozen boxes)."""
    from moca3d_cli.config.eval import EvalConfig

    return section("eval", EvalConfig, **{"num_workers": 0, **changes})
