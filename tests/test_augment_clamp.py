"""Corner labels after rotation are clamped to [0, 1] as the reference does (aug.clamp_corners, issue 13.4)."""

import torch
from recipes import section

from moca3d_cli.config.train import AugConfig
from moca3d_cli.data.augment import FeatureAugment, rotate_labels, rotate_points
from moca3d_cli.geometry import canonical_order
from moca3d_cli.recipe_loader import load_sections
from moca3d_cli.stages.train import SECTIONS


def _labels(top_right=(0.999, 0.001)):
    # the top-right corner near (or on) the frame's corner: a turn pushes it past a border
    corners = torch.tensor([[0.30, 0.70], [0.45, 0.72], [0.60, 0.71], [0.75, 0.69],
                            [0.32, 0.40], [0.47, 0.42], [0.62, 0.41], list(top_right)])
    corners = corners[torch.as_tensor(canonical_order(corners.numpy()))]
    return {"corners_norm": corners, "depth_virtual": torch.arange(8, dtype=torch.float32) + 10.0,
            "box_norm": torch.tensor([0.28, 0.0, 1.0, 0.74]),
            "features": torch.zeros(2, 4, 4), "pad_box": torch.tensor([0, 64, 512, 384])}


def test_rotation_past_the_border_gives_a_clamped_label():
    s = _labels()
    free = rotate_labels(s, 10.0, clamp_corners=False)["corners_norm"]
    clamped = rotate_labels(s, 10.0)["corners_norm"]
    assert free.min() < 0                                       # turned past the top border
    top_right = rotate_points(torch.tensor([0.999, 0.001]), 10.0)
    i = int(torch.linalg.norm(free - top_right, dim=1).argmin())
    assert clamped[i, 1] == 0.0 and torch.isclose(clamped[i, 0], top_right[0])
    assert torch.equal(clamped, free.clamp(0.0, 1.0))         # same order, clamped values
    assert ((clamped >= 0) & (clamped <= 1)).all()


def test_recipe_key_and_training_augment_follow_it():
    sections = load_sections("omni3d_paper", None, SECTIONS)
    assert sections["aug"].clamp_corners is True
    off = load_sections("omni3d_paper", ["aug.clamp_corners=false"], SECTIONS)["aug"]
    assert off.clamp_corners is False
    outside = {True: 0, False: 0}
    for clamp in (True, False):
        aug = FeatureAugment(section("aug", AugConfig, flip_prob=0.0, rotation_deg=10.0, noise_start_epoch=99,
                                     clamp_corners=clamp))
        for seed in range(5):       # seed 0 draws -0.07°: a corner exactly on the frame's corner still leaves it
            out = aug(_labels((1.0, 0.0)), 0, torch.Generator().manual_seed(seed))
            assert out["aug_rotate"] and out["aug_angle"] != 0
            c = out["corners_norm"]
            outside[clamp] += int(((c < 0) | (c > 1)).any())
    assert outside == {True: 0, False: 5}
