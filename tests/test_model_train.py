"""One optimisation step for MoCA3D and its ablations (direct head, no box prior)."""

import pytest
import torch
from recipes import letterbox_px, loss_config, model_config

from moca3d_cli.model import build_model, load_model, save_checkpoint
from moca3d_cli.model.losses import MoCA3DLoss

SMALL = dict(feature_channels=32, d_model=64, nhead=4, encoder_layers=1, decoder_layers=1, dim_feedforward=64,
             heatmap_size=64)  # one upsampling stage keeps the steps fast


def _batch(B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    xy = 0.2 + 0.3 * torch.rand(B, 2, generator=g)
    box = torch.cat([xy, xy + 0.25], dim=1)
    corners = box[:, None, :2] + 0.25 * torch.rand(B, 8, 2, generator=g)
    mask = torch.zeros(B, 512, 512, dtype=torch.bool)
    mask[0, :64] = True
    return (torch.randn(B, 32, 32, 32, generator=g), box,
            {"padding_mask": mask, "corners_norm": corners, "depth_virtual": 1 + 30 * torch.rand(B, 8, generator=g)})


@pytest.mark.parametrize("variant", [{}, {"head": "direct"}, {"use_box_prior": False}, {"augment_per_sample": True}])
def test_one_training_step(variant, tmp_path):
    torch.manual_seed(0)
    cfg = model_config(**SMALL, **variant)
    model = build_model(cfg).train()
    features, box, batch = _batch()
    criterion = MoCA3DLoss(loss_config(), letterbox_px())
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    losses = criterion(model(features, box, batch["padding_mask"]), batch, epoch=10, num_epochs=20)
    assert torch.isfinite(losses["total"])
    assert losses["total"] > 0
    losses["total"].backward()
    # Every trainable tensor takes part (DDP runs with find_unused_parameters=False).
    unused = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not unused, unused
    opt.step()
    changed = [k for k, v in model.state_dict().items() if not torch.equal(v, before[k])]
    assert "conv1x1.weight" in changed
    assert ("box_prior_proj.0.weight" in changed) == cfg.use_box_prior
    if cfg.head == "direct":
        assert not any(k.startswith(("prediction_heads", "upsample.up")) for k in model.state_dict())
    # The trained variant round-trips through its checkpoint.
    path = save_checkpoint(tmp_path / "v.safetensors", model, cfg)
    loaded = load_model(path)
    with torch.no_grad():
        model.eval()
        a, b = model(features, box, batch["padding_mask"]), loaded(features, box, batch["padding_mask"])
    assert torch.equal(a["corners_px"], b["corners_px"])


def test_training_mode_is_seeded_and_augments():
    cfg = model_config(**SMALL, dropout=0.0)
    model = build_model(cfg).train()
    features, box, batch = _batch()
    runs = []
    for seed in (5, 5, 6):
        torch.manual_seed(seed)
        runs.append(model(features, box, batch["padding_mask"])["heatmaps"])
    assert torch.equal(runs[0], runs[1])
    assert not torch.equal(runs[0], runs[2])


def test_bf16_autocast_forward_backward():
    model = build_model(model_config(**SMALL)).train()
    features, box, batch = _batch()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(features, box, batch["padding_mask"])
        losses = MoCA3DLoss(loss_config(), letterbox_px())(out, batch, epoch=10, num_epochs=20)
    losses["total"].backward()
    assert torch.isfinite(losses["total"])
    assert out["corners_px"].dtype == torch.float32
