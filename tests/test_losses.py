"""MoCA3D losses against the reference's values, the two weight schedules and the target heatmaps."""

import json

import pytest
import torch
from recipes import letterbox_px, loss_config
from safetensors.torch import load_file

from moca3d_cli.model.losses import MoCA3DLoss, loss_weights, target_heatmaps

LOSS_KEYS = {"total": "total_loss", "loss_corners": "loss_corners", "loss_depths": "loss_depths",
             "loss_coarse": "loss_coarse", "loss_fine": "loss_fine",
             "weight_coarse": "weight_coarse", "weight_fine": "weight_fine", "weight_depth": "weight_depth"}


@pytest.fixture(scope="module")
def fixture_batch(reference):
    fx = load_file(str(reference / "official_forward_seed0.safetensors"))
    outputs = {"heatmaps": fx["output.corner heatmaps"], "depth_maps": fx["output.corner depths"],
               "corners_px": fx["output.corner coords"], "depths_virtual": fx["output.sampled depths"]}
    batch = {"padding_mask": fx["input.padding_mask"], "corners_norm": fx["input.gt_corners"],
             "depth_virtual": fx["input.gt_depths"]}
    expected = json.loads((reference / "official_loss_seed0.json").read_text())
    return outputs, batch, expected["loss_by_epoch(eval-mode outputs, num_epochs=120)"]


@pytest.mark.parametrize("epoch", [0, 5, 6, 60, 119])
def test_losses_match_reference(fixture_batch, epoch):
    outputs, batch, expected = fixture_batch
    got = MoCA3DLoss(loss_config(), letterbox_px())(outputs, batch, epoch, 120)
    for ours, theirs in LOSS_KEYS.items():
        assert float(got[ours]) == pytest.approx(expected[str(epoch)][theirs], rel=1e-4, abs=1e-12), ours


def test_paper_schedule_ramps_from_zero():
    cfg = loss_config(schedule="paper")
    assert loss_weights(cfg, 5, 120)[1:] == (0.0, 0.0)
    assert loss_weights(cfg, 6, 120)[1:] == pytest.approx((0.0, 0.0))
    _, w_fine, w_depth = loss_weights(cfg, 63, 120)
    assert w_fine == pytest.approx(1.0)
    assert w_depth == pytest.approx(2.5)   # halfway after warm-up
    ref = loss_weights(loss_config(), 6, 120)
    assert ref[1:] == (2.0, 1.0)                                            # reference: step to 2 and 1


def test_target_heatmap_sigma_and_peak():
    # Corners on a circle of radius 40 cells around (64, 64): 2σ² = (0.2·40)² = 64.
    angles = torch.arange(8) * (2 * torch.pi / 8)
    corners = torch.stack([64 + 40 * angles.cos(), 64 + 40 * angles.sin()], dim=-1)[None] / 128
    hm = target_heatmaps(corners, 128)
    c = (corners[0, 0] * 128).round().long()
    assert hm[0, 0, c[1], c[0]] == pytest.approx(1.0, abs=1e-5)
    assert hm[0, 0, c[1], c[0] + 8] == pytest.approx(torch.exp(torch.tensor(-1.0)).item(), rel=1e-4)
    # A tiny box floors 2σ² at 2 (σ = 1 cell); off-image corners are pulled onto the border.
    tiny = torch.full((1, 8, 2), 0.5)
    hm = target_heatmaps(tiny, 128)
    assert hm[0, 0, 64, 65] == pytest.approx(torch.exp(torch.tensor(-0.5)).item(), rel=1e-5)
    out = target_heatmaps(torch.tensor([[[1.5, -0.2]] * 8]), 128)
    assert out[0, 0, 0, 127] == pytest.approx(1.0)


def test_direct_loss_uses_corners_and_normalised_depths():
    B = 2
    corners = torch.rand(B, 8, 2)
    depths = torch.rand(B, 8) * 150
    outputs = {"corners_px": corners * 512, "depths_virtual": depths.clamp(max=100)}
    batch = {"padding_mask": torch.zeros(B, 512, 512, dtype=torch.bool), "corners_norm": corners,
             "depth_virtual": depths}
    got = MoCA3DLoss(loss_config(), letterbox_px())(outputs, batch, 10, 120)
    assert float(got["total"]) == pytest.approx(0.0, abs=1e-6)   # a perfect prediction, above-range depths clamped
    outputs["corners_px"] = outputs["corners_px"] + 5.12       # 0.01 normalised = beta: loss 0.005 per coord
    got = MoCA3DLoss(loss_config(), letterbox_px())(outputs, batch, 10, 120)
    assert float(got["loss_fine"]) == pytest.approx(0.005, rel=1e-3)
    assert float(got["total"]) == pytest.approx(2.0 * 0.005, rel=1e-3)
