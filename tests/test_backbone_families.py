"""The backbone families: the recipe names one, a store records it, and the normalisation is the family's."""

import dataclasses
import re
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from moca3d_cli.config.data import FeaturesConfig
from moca3d_cli.data.features import check_compatible, read_attrs
from moca3d_cli.data.images import to_model_input
from moca3d_cli.errors import MocaError
from moca3d_cli.geometry import letterbox, letterbox_image
from moca3d_cli.model.backbone import checkpoint_file, load_backbone
from moca3d_cli.model.backbone_families import DEFAULT_FAMILY, DINOV3, FAMILIES
from moca3d_cli.model.random_backbone import make_random_original_checkpoint
from moca3d_cli.predictor import normalise
from moca3d_cli.recipe_loader import load_sections

PACKAGE = Path(__file__).resolve().parents[1] / "moca3d_cli"
# A family that is not DINOv3 in the one way that reaches the pixels.
HALF = dataclasses.replace(DINOV3, name="half", mean=(0.5, 0.5, 0.5), std=(0.5, 0.5, 0.5))

pytestmark = pytest.mark.usefixtures("one_thread")


def test_the_recipe_names_the_family_and_an_unknown_one_is_one_line_naming_the_key():
    cfg = load_sections("omni3d_paper", None, {"features": FeaturesConfig})["features"]
    assert cfg.backbone_family == DEFAULT_FAMILY == "dinov3" and DEFAULT_FAMILY in FAMILIES
    with pytest.raises(MocaError, match=r"omni3d_paper\.yaml \+ overrides: 'features\.backbone_family' must be one "
                                        r"of \['dinov3'\], got 'siglip'"):
        load_sections("omni3d_paper", ["features.backbone_family=siglip"], {"features": FeaturesConfig})


def test_an_unknown_family_is_refused_before_the_checkpoint_is_read(tmp_path):
    with pytest.raises(MocaError, match=r"^features\.backbone_family 'siglip': unknown backbone family "
                                        r"\(known: dinov3\)$"):
        load_backbone(tmp_path / "nope.pth", device="cpu", family="siglip")


def test_a_loaded_backbone_carries_its_family(tmp_path):
    path = make_random_original_checkpoint(tmp_path / "b.pth", embed_dim=32, depth=1, num_heads=2)
    net = load_backbone(path, device="cpu")
    assert net.family is DINOV3 and net.patch_size == 16 and net.num_prefix_tokens == 5
    assert checkpoint_file(path) == path


def test_inputs_are_normalised_with_the_family_mean_and_std():
    image = np.random.default_rng(0).integers(0, 256, (40, 70, 3), dtype=np.uint8)
    lb = letterbox(70, 40, 64)
    boxed = letterbox_image(image, lb)
    ours, dino = to_model_input(image, lb, HALF), to_model_input(image, lb, DINOV3)
    torch.testing.assert_close(ours, (torch.from_numpy(boxed).permute(2, 0, 1).float() / 255 - 0.5) / 0.5)
    assert not torch.allclose(ours, dino)
    # The predictor's lookup table is the family's too, element for element.
    assert torch.equal(normalise([boxed], HALF)[0], ours) and torch.equal(normalise([boxed], DINOV3)[0], dino)


def test_the_normalisation_numbers_live_only_in_the_registry():
    holders = sorted(str(p.relative_to(PACKAGE)) for p in PACKAGE.rglob("*.py")
                     if re.search(r"0\.485|0\.229", p.read_text()))
    # SAM2 (box completion, not a feature backbone) normalises for its own image encoder.
    assert holders == ["boxfill/sam2.py", "model/backbone_families.py"]


def test_a_store_made_before_the_family_was_recorded_reads_as_dinov3(tmp_path):
    with h5py.File(tmp_path / "old.h5", "w") as f:
        f.attrs["backbone"] = "dinov3_vitl16"
    with h5py.File(tmp_path / "old.h5", "r") as f:
        old = read_attrs(f)
    assert old["backbone_family"] == "dinov3"
    check_compatible(tmp_path / "old.h5", {"backbone": "dinov3_vitl16"}, {"backbone_family": "dinov3"})
    with pytest.raises(MocaError, match="attribute 'backbone_family' is 'dinov3' but this run has 'half'"):
        check_compatible(tmp_path / "old.h5", {"backbone": "dinov3_vitl16"}, {"backbone_family": "half"})


def test_the_recipe_names_the_registered_families():
    import typing

    from moca3d_cli.config.data import DEFAULT_BACKBONE_FAMILY, BackboneFamilyName
    from moca3d_cli.model.backbone_families import FAMILIES

    assert set(typing.get_args(BackboneFamilyName)) == set(FAMILIES) and DEFAULT_BACKBONE_FAMILY in FAMILIES
