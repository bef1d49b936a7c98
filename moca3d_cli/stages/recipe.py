"""`moca3d config`: a recipe resolved (its `base:` chain, then overrides), every section it has.

Every recipe section (commands.py's `SECTIONS`) is printed; a stage's own section (`OWN_SECTIONS`: demo,
pretrain, demo_model) where the recipe has it. A top-level key that is no section is an error, so the
output holds everything the recipe says.
"""

from __future__ import annotations

import sys
from pathlib import Path

import yaml

from ..commands import ALL_SECTIONS, OWN_SECTIONS, SECTIONS
from ..errors import MocaError
from ..recipe_loader import load_sections, read_recipe, recipe_path, to_dict, unknown_name


def resolve_recipe(recipe: str | Path, overrides: list[str] | None = None, *, as_dict: bool = False) -> dict:
    """Every section of `recipe` with `overrides` applied, as dataclasses (or plain data)."""
    present, path = read_recipe(recipe)
    for name in present:
        if name not in ALL_SECTIONS:
            raise MocaError(f"{path}: " + unknown_name("recipe section", name, list(ALL_SECTIONS)))
    own = {name: cls for name, cls in OWN_SECTIONS.items() if name in present}
    sections = load_sections(recipe, overrides, {**SECTIONS, **own})
    return {name: to_dict(cfg) for name, cfg in sections.items()} if as_dict else sections


def run_config(recipe: str | Path, overrides: list[str] | None = None) -> str:
    """Print the resolved recipe as YAML (what a run records) and return the text."""
    header = (f"# moca3d config {recipe}{''.join(' ' + o for o in overrides or [])}: {recipe_path(recipe)} resolved\n"
              "# (train.datasets / eval.datasets []: every source in the data, all six of Omni3D)\n")
    text = header + yaml.safe_dump(resolve_recipe(recipe, overrides, as_dict=True), sort_keys=False,
                                   allow_unicode=True)
    # the YAML is the command's output (redirected to a file, passed back as --recipe): printed also with --quiet
    sys.stdout.write(text)
    return text
