"""The settings `moca3d train` reads: the recipe of all its sections (each a dataclass of config/), and loading
one (from a recipe, or from a run's own `config.yaml` to resume it) with every value range-checked
(ranges.py), so a bad value ends at load time in one line naming `section.KEY` and the allowed range.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

from ...commands import COMMANDS, TRAIN_SECTIONS
from ...config.model import CubeConfig, MoCA3DConfig
from ...config.train import AugConfig, CubeLossConfig, LossConfig, TrainConfig
from ...errors import MocaError
from ...model import load_model
from ...model.cube import fine_tune_config
from ...recipe_loader import load_sections, recipe_path

CONFIG_FILE = "config.yaml"
PAPER = "omni3d_paper"


@dataclass
class TrainRecipe:
    """The sections `moca3d train` reads; saved whole as the run's `config.yaml`."""

    model: MoCA3DConfig
    loss: LossConfig
    train: TrainConfig
    aug: AugConfig
    cube: CubeConfig
    cube_loss: CubeLossConfig


SECTIONS = dict(zip(TRAIN_SECTIONS, (MoCA3DConfig, LossConfig, TrainConfig, AugConfig, CubeConfig, CubeLossConfig),
                    strict=True))


def load_recipe(recipe: str | Path | None, overrides: list[str] | None = None,
                values: dict | None = None) -> TrainRecipe:
    """The train sections of `recipe` with `values` (typed, by dotted key) and `overrides` on top, checked."""
    sections = load_sections(recipe_path(recipe) if recipe is not None else None, overrides, SECTIONS,
                             values=values)
    return checked_recipe(sections, recipe)


def checked_recipe(sections: dict, recipe: str | Path | None) -> TrainRecipe:
    """The train sections of loaded `sections` (other sections in it are left out) as one recipe, with the
    rules that tie their keys together checked."""
    out = TrainRecipe(**{name: sections[name] for name in TRAIN_SECTIONS})
    source = str(recipe or "recipe")
    out.model.validate(str(recipe or "model"))
    out.train.validate(source)
    if out.train.task == "cube":
        out.cube.validate(f"{recipe or 'recipe'} cube")
        aug = out.aug
        if aug.enabled and (aug.rotation_deg > 0 or aug.flip_prob > 0):
            # A turned or mirrored feature map has no matching camera-frame box to supervise the cube with.
            raise MocaError(f"{recipe or 'recipe'}: train.task cube needs aug.rotation_deg 0 and aug.flip_prob 0 "
                            f"(got {aug.rotation_deg:g}, {aug.flip_prob:g}); feature noise and box jitter may stay")
    return out


def cube_recipe(recipe: TrainRecipe, init: Path | None) -> TrainRecipe:
    """A cube recipe with the `model:` section of the checkpoint it fine-tunes (its architecture and
    inference settings; the recipe's dropout and masking)."""
    if init is None:
        raise MocaError("train.task cube fine-tunes a MoCA3D checkpoint: pass --init CKPT (a `moca3d train` "
                        "checkpoint or the released moca3d.safetensors)")
    arch = load_model(init).config
    return dataclasses.replace(recipe, model=fine_tune_config(arch, recipe.model))


def resume_recipe(out: Path, overrides: list[str] | None = None, values: dict | None = None) -> TrainRecipe:
    """The run's saved `config.yaml`, with overrides on top (e.g. more epochs, other workers)."""
    path = Path(out) / CONFIG_FILE
    if not path.is_file():
        raise MocaError(f"{out}: no {CONFIG_FILE}; nothing to resume (start it without --resume)")
    return load_recipe(path, overrides, values)


def resolve_run(recipe: str | None, overrides: list[str], flags: dict, out: Path | None,
                resume: bool) -> tuple[TrainRecipe, Path]:
    """`moca3d train`'s recipe and run folder: a new run reads `recipe` (default the paper's) into `out`
    (default runs/train/<recipe>); `resume` continues `out` with its own config.yaml unless a recipe is
    named. `flags` are train's options by name (commands.py maps them to keys)."""
    flag_keys = COMMANDS["train"].flags
    values = {flag_keys[k]: v for k, v in flags.items() if v is not None}
    if resume:
        if out is None:
            raise MocaError("--resume: name the run to continue with --out DIR")
        cfg = load_recipe(recipe, overrides, values) if recipe is not None else resume_recipe(out, overrides, values)
        return cfg, out
    return load_recipe(recipe or PAPER, overrides, values), out or default_out(recipe or PAPER)


def default_out(recipe: str | Path, root: Path = Path("runs/train")) -> Path:
    """runs/train/<recipe stem>, then <stem>2, <stem>3, ... if taken."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        raise MocaError("--out: name the run folder under torchrun (every rank must write to the same one)")
    stem = Path(str(recipe)).name.removesuffix(".yaml")
    out, n = root / stem, 1
    while out.exists():
        n += 1
        out = root / f"{stem}{n}"
    return out
