"""The settings `moca3d train` reads: the `train:` section, the recipe of all its sections, and loading
one (from a recipe, or from a run's own `config.yaml` to resume it) with every value range-checked
(ranges.py), so a bad value ends at load time in one line naming `section.KEY` and the allowed range.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from ...commands import COMMANDS, TRAIN_SECTIONS
from ...data.augment import AugConfig
from ...errors import MocaError
from ...model import CubeConfig, MoCA3DConfig, load_model
from ...model.cube import fine_tune_config
from ...model.cube_loss import CubeLossConfig
from ...model.losses import LossConfig
from ...recipe_loader import load_sections, recipe_path

CONFIG_FILE = "config.yaml"
PAPER = "omni3d_paper"


@dataclass
class TrainConfig:
    seed: int
    epochs: int
    epoch_length: int  # annotations drawn per epoch (rounded up to whole optimizer steps)
    warmup_epochs: float
    batch_size: int  # per process and micro-batch
    effective_batch_size: int  # batch_size × accumulation × world size; accumulation follows
    lr: float
    weight_decay: float
    # First key that is a substring of a parameter name sets its LR multiplier.
    lr_multipliers: dict[str, float]
    # Besides 1-D tensors and biases, names containing these are not decayed (the reference's list).
    no_decay: list[str]
    clip_grad_norm: float
    ema_decay: float  # 0 disables the EMA
    amp: Literal["auto", "off", "bf16", "fp16"]
    device: str
    num_workers: int
    datasets: list[str]  # sources to use; empty = all
    # per epoch at most this many annotations of one image can be drawn (a random subset, new every
    # epoch; the reference's feature training caps at 4, `--max-cap`); None: no cap
    max_annotations_per_image: int | None
    train_split: str
    val_split: str
    val_samples: int
    val_batch_size: int
    # moca3d: the network on its own losses; cube: MoCA3D-Cube fine-tuned from --init on the Cube loss.
    task: Literal["moca3d", "cube"]

    def validate(self, source: str = "train") -> TrainConfig:
        """Raise a MocaError naming the first value the ranges (ranges.py, checked at load) do not cover."""
        cap = self.max_annotations_per_image
        if cap is not None and (isinstance(cap, bool) or not isinstance(cap, int) or cap < 1):
            raise MocaError(f"{source}: train.max_annotations_per_image must be an integer ≥ 1 or null, got {cap!r}")
        for name, scale in self.lr_multipliers.items():
            if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale > 0:
                raise MocaError(f"{source}: train.lr_multipliers.{name} must be > 0, got {scale!r}")
        # The world-size half of this rule is checked when the run starts (plan.py).
        if self.effective_batch_size % self.batch_size:
            raise MocaError(f"{source}: train.effective_batch_size {self.effective_batch_size} is not a multiple of "
                            f"train.batch_size {self.batch_size}; change one of them")
        return self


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
    out = TrainRecipe(**sections)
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
