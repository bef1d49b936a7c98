"""What each command reads from a recipe, the one table the CLI, its --help and `moca3d config` use.

`SECTIONS` names every recipe section and the dataclass that reads it, `OWN_SECTIONS` the sections only
some recipes have (all in config/, which imports no torch: `moca3d prepare` never imports it). `COMMANDS`
says which sections a command reads whole, which single keys of other sections it reads, which of its
flags sets which key, and which keys only its command line may set (eval and predict run a checkpoint's
own network: `model.nhead` names the head count of one that records no config and is never taken from a
recipe).

The override grammar: an argument shaped `section.key=value` is an override, and its section must be
a recipe section (one the command reads: load() says so otherwise); any other argument is a path, or,
where the command takes none, an error that says so. A file whose name looks like an override is
named `./NAME`, which no override matches.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from .config.data import FeaturesConfig, PrepareConfig
from .config.demo import DemoConfig, DemoModelConfig, PretrainConfig
from .config.eval import CompareConfig, EvalConfig
from .config.model import CubeConfig, MoCA3DConfig
from .config.predict import PredictConfig
from .config.serve import ServeConfig
from .config.train import AugConfig, CubeLossConfig, LossConfig, TrainConfig
from .errors import MocaError

SECTIONS: dict[str, type] = {
    "prepare": PrepareConfig, "features": FeaturesConfig, "model": MoCA3DConfig, "loss": LossConfig,
    "train": TrainConfig, "aug": AugConfig, "cube": CubeConfig, "cube_loss": CubeLossConfig, "eval": EvalConfig,
    "compare": CompareConfig, "predict": PredictConfig, "serve": ServeConfig,
}
# Sections only some recipes have: one stage's own settings (`moca3d config` prints them where present).
OWN_SECTIONS: dict[str, type] = {"demo": DemoConfig, "pretrain": PretrainConfig, "demo_model": DemoModelConfig}
ALL_SECTIONS = {**SECTIONS, **OWN_SECTIONS}
TRAIN_SECTIONS = ("model", "loss", "train", "aug", "cube", "cube_loss")


@dataclass(frozen=True)
class Command:
    sections: tuple[str, ...]                         # recipe sections read whole
    keys: dict[str, Any] = field(default_factory=dict)   # single keys of other sections, with their types
    flags: dict[str, str] = field(default_factory=dict)  # CLI option (parameter name) -> the key it sets
    line_keys: dict[str, Any] = field(default_factory=dict)   # keys only the command line sets
    implies: dict[str, dict[str, Any]] = field(default_factory=dict)   # a flag given sets these, under `flags`

    @property
    def reads(self) -> list[str]:
        return [*self.sections, *self.keys, *self.line_keys]


COMMANDS = {
    "prepare": Command(("prepare",), keys={"model.input_size": int},
                       flags={"box_fill": "prepare.box_fill", "sam2": "prepare.sam2_checkpoint",
                              "device": "prepare.device", "splits": "prepare.splits"},
                       implies={"boxes": {"prepare.box_fill": "sam2"}}),
    "cache-features": Command(("features",), flags={"device": "features.device", "batch_size": "features.batch_size",
                                                    "dtype": "features.dtype",
                                                    "skip_bad_images": "features.skip_bad_images"}),
    "train": Command(TRAIN_SECTIONS, flags={"device": "train.device"}),
    "eval": Command(("eval",), flags={"split": "eval.split", "device": "eval.device"},
                    line_keys={"model.nhead": Optional[int]}),
    # prepare.min_area_px: the smallest box training saw, predict's default for "too small"
    "predict": Command(("predict",), keys={"prepare.min_area_px": float},
                       flags={k: f"predict.{k}" for k in ("device", "dtype", "batch_size", "min_score", "categories",
                                                          "overlays", "heatmaps", "control", "ignore_exif")},
                       line_keys={"model.nhead": Optional[int]}),
    "compare": Command(("compare",)),
    # --seed seeds the synthetic scenes and the training (train.seed; an override of it still wins)
    "demo": Command(("prepare", "features", *TRAIN_SECTIONS, "eval", "predict", "demo"), flags={"seed": "train.seed"}),
    "model-info": Command(("model",)),
    "serve": Command(("serve",), flags={k: f"serve.{k}" for k in ("host", "port", "workers", "device", "threads")}),
    "pretrain-backbone": Command(("pretrain",)),   # stages/pretrain_backbone.load_config reads it
    "train-demo-model": Command(("demo_model", "prepare", "features", *TRAIN_SECTIONS)),   # stages/demo_model
}

_OVERRIDE = re.compile(r"([A-Za-z_]\w*)\.[\w.]+=.*", re.S)


def split_arguments(command: str, args: list[str], *, paths: bool) -> tuple[list[str], list[Path]]:
    """`args` as (overrides, paths) by the override grammar; `paths=False`: a path is an error."""
    from .recipe_loader import unknown_name

    known = [*SECTIONS, *(s for s in COMMANDS[command].sections if s not in SECTIONS)]
    overrides, found = [], []
    for arg in args:
        m = _OVERRIDE.fullmatch(arg)
        if m and m[1] in known:
            overrides.append(arg)
        elif m:
            raise MocaError(f"'{arg}': " + unknown_name("recipe section", m[1], known)
                            + (f"; a file of that name is ./{arg}" if paths else ""))
        elif paths:
            found.append(Path(arg))
        else:
            reads = ", ".join(COMMANDS[command].reads)
            raise MocaError(f"'{arg}': not an override of a recipe section (moca3d {command} reads {reads}, "
                            f"as section.KEY=VALUE)")
    return overrides, found


def _line_values(command: str, line: list[str]) -> dict:
    from .recipe_loader import load_sections

    spec = COMMANDS[command]
    given = {pair.split("=", 1)[0] for pair in line}
    values = load_sections(None, line, {}, keys={k: t for k, t in spec.line_keys.items() if k in given})
    return {**dict.fromkeys(spec.line_keys), **values}


def load(command: str, recipe, overrides: list[str], flags: dict[str, Any] | None = None) -> dict:
    """The sections and keys `command` reads from `recipe`, with its flags (by parameter name; None:
    not given) and overrides applied; a key only the command line sets is None when it was not given."""
    from .recipe_loader import load_sections

    spec = COMMANDS[command]
    line = [o for o in overrides if o.split("=", 1)[0] in spec.line_keys]
    rest = [o for o in overrides if o not in line]
    for pair in rest:
        section = pair.split(".", 1)[0]
        only = [k for k in spec.line_keys if k.startswith(section + ".")]
        if only and section not in spec.sections:
            raise MocaError(f"override '{pair}': {command} runs the checkpoint's own network; only "
                            f"{', '.join(only)} (for a checkpoint that records no config) may be given")
    # a path option sets a string key (the recipe holds paths as text)
    given = {name: str(v) if isinstance(v, Path) else v for name, v in (flags or {}).items() if v is not None}
    values = {k: v for name in given for k, v in spec.implies.get(name, {}).items()}
    values.update({spec.flags[name]: v for name, v in given.items() if name in spec.flags})
    sections = load_sections(recipe, rest, {name: ALL_SECTIONS[name] for name in spec.sections}, keys=spec.keys,
                             values=values)
    return {**sections, **_line_values(command, line)} if spec.line_keys else sections
