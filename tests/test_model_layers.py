"""The network's parts: encodings, box prior, token masking, key padding and its NaN guard, soft-argmax."""

import math

import pytest
import torch
from recipes import model_config

from moca3d_cli.model import build_model
from moca3d_cli.model.box_embedding import box_keypoints
from moca3d_cli.model.box_prior import box_prior_map
from moca3d_cli.model.position_encoding import PositionEmbeddingSine
from moca3d_cli.model.soft_argmax import SoftArgmax2D, sample_depths
from moca3d_cli.model.token_masking import block_keep_mask, ensure_one_kept, sample_keep_mask
from moca3d_cli.model.transformer import guard_key_padding, patch_padding_mask

SMALL = dict(feature_channels=32, d_model=64, nhead=4, encoder_layers=1, decoder_layers=1, dim_feedforward=64)


def test_image_pe_is_unnormalised_and_y_first():
    pe = PositionEmbeddingSine(192, model_config().pe_temperature)(torch.zeros(1, 1, 32, 32))
    assert pe.shape == (1, 384, 32, 32)
    i, j = 2, 5                              # row 2 -> y = 3, column 5 -> x = 6 (1-based, no 2π)
    assert pe[0, 0, i, j].item() == pytest.approx(math.sin(3))
    assert pe[0, 1, i, j].item() == pytest.approx(math.cos(3))
    assert pe[0, 192, i, j].item() == pytest.approx(math.sin(6))
    dim_t = 10000 ** (2 * 1 / 192)           # channels 2, 3 share the second frequency
    assert pe[0, 2, i, j].item() == pytest.approx(math.sin(3 / dim_t))
    assert pe[0, 195, i, j].item() == pytest.approx(math.cos(6 / dim_t))


def test_box_keypoints_order():
    kp = box_keypoints(torch.tensor([[0.1, 0.2, 0.5, 0.6]]))[0]
    expected = [[0.1, 0.2], [0.5, 0.2], [0.1, 0.6], [0.5, 0.6], [0.3, 0.2], [0.3, 0.6], [0.1, 0.4], [0.5, 0.4],
                [0.3, 0.4]]
    assert torch.allclose(kp, torch.tensor(expected))


def test_box_tokens_encode_x_before_y_with_2pi():
    model = build_model(model_config(**SMALL))
    emb = model.box_embedding
    captured = {}
    emb.mlp.register_forward_hook(lambda m, inp, out: captured.setdefault("pos", inp[0]))
    emb(torch.tensor([[0.1, 0.2, 0.5, 0.6]]))
    pos = captured["pos"][0]                  # (9, 64): [x (32), y (32)]
    assert pos[0, 0].item() == pytest.approx(math.sin(2 * math.pi * 0.1), abs=1e-6)
    assert pos[0, 32].item() == pytest.approx(math.sin(2 * math.pi * 0.2), abs=1e-6)
    assert pos[1, 0].item() == pytest.approx(math.sin(2 * math.pi * 0.5), abs=1e-6)


def test_box_prior_map_values_and_clamp():
    box = torch.tensor([[0.25, 0.5, 0.75, 0.75]])
    prior = box_prior_map(box, 32, 32, clamp=4.0)
    i, j = 20, 8                              # centre (0.640625, 0.265625)
    x, y = (j + 0.5) / 32, (i + 0.5) / 32
    expected = [(x - 0.5) / 0.5, (y - 0.625) / 0.25, (x - 0.25) / 0.5, (y - 0.5) / 0.25]
    assert prior[0, :, i, j].tolist() == pytest.approx(expected, abs=1e-6)
    thin = box_prior_map(torch.tensor([[0.5, 0.5, 0.5, 0.5]]), 32, 32, clamp=4.0)
    assert thin.abs().max() == 4.0


def test_block_mask_drops_4x4_blocks_around_seeds():
    torch.manual_seed(0)
    keep = block_keep_mask(64, 32, 32, 0.25, 4, "cpu")
    dropped = (~keep).float().mean().item()
    assert 0.15 < dropped < 0.35              # γ is chosen for ≈ 25 % (overlaps lower it)
    seeds = torch.zeros(1, 1, 32, 32)
    seeds[0, 0, 10, 10] = 1
    grown = torch.nn.functional.max_pool2d(seeds, 4, stride=1, padding=2)[..., :32, :32] > 0
    assert grown[0, 0].nonzero().min(0).values.tolist() == [9, 9]   # rows/cols i−1 … i+2
    assert grown[0, 0].nonzero().max(0).values.tolist() == [12, 12]


def test_keep_mask_never_empty_and_per_sample_modes():
    keep = ensure_one_kept(torch.zeros(3, 1, 4, 4, dtype=torch.bool))
    assert keep.flatten(1).sum(1).tolist() == [1, 1, 1]
    torch.manual_seed(1)
    keep = sample_keep_mask(4, 32, 32, "cpu", 1.0, 0.0, 4)      # drop everything: one token survives
    assert keep.flatten(1).sum(1).tolist() == [1, 1, 1, 1]
    torch.manual_seed(2)
    keep = sample_keep_mask(256, 32, 32, "cpu", 0.25, 0.5, 4, per_sample=True)
    # Per-sample mode mixes block samples (isolated drops impossible) and random ones in one batch.
    drops = (~keep).float()
    neighbours = torch.nn.functional.conv2d(drops, torch.ones(1, 1, 3, 3), padding=1) - drops
    isolated = ((drops > 0) & (neighbours == 0)).flatten(1).any(1)
    assert 0 < isolated.sum() < 256


def test_patch_padding_rule_and_nan_guard():
    mask = torch.zeros(1, 512, 512, dtype=torch.bool)
    mask[0, :24] = True                       # row of patches 0 fully padded, row 1 half padded
    tokens = patch_padding_mask(mask, (32, 32)).view(32, 32)
    assert tokens[0].all()
    assert not tokens[1].any()
    kpm = torch.tensor([[True, True, True], [True, False, True]])
    assert guard_key_padding(kpm).tolist() == [[False, False, False], [True, False, True]]


@pytest.mark.parametrize("training", [False, True])
def test_fully_masked_sample_gives_no_nan(training):
    cfg = model_config(**SMALL, token_mask_prob=1.0)
    model = build_model(cfg).train(training)
    torch.manual_seed(0)
    x = torch.randn(2, 32, 32, 32)
    box = torch.tensor([[0.2, 0.2, 0.6, 0.7], [0.1, 0.3, 0.5, 0.5]])
    mask = torch.zeros(2, 512, 512, dtype=torch.bool)
    mask[1] = True                            # every key of sample 1 is padding
    out = model(x, box, mask, return_decoder_feat=True)
    for key, value in out.items():
        assert torch.isfinite(value).all(), key
    if not training:
        # The guard falls back to unmasked attention: the decoder sees sample 1 as if unpadded.
        with torch.no_grad():
            free = model(x, box, torch.zeros_like(mask), return_decoder_feat=True)
        assert torch.allclose(out["decoder_feat"][1], free["decoder_feat"][1], atol=1e-5)


def test_soft_argmax_padding_fix():
    heat = torch.zeros(1, 1, 128, 128)
    heat[0, 0, 100, 20] = 0.05                # a weak peak inside the image, padding is 0
    valid = torch.zeros(1, 1, 128, 128)
    valid[:, :, 64:] = 1
    beta = model_config().soft_argmax_beta
    ref = SoftArgmax2D(beta)(heat, valid)[0, 0]
    fixed = SoftArgmax2D(beta, mask_padding=True)(heat, valid)[0, 0]
    # Reference: exp(0) weight on every padded cell pulls the estimate towards the map's centre.
    assert ref[1] < 90
    w = torch.exp(100 * heat[0, 0]) * valid[0, 0]
    w = w / w.sum()
    ys, xs = torch.meshgrid(torch.arange(128.0), torch.arange(128.0), indexing="ij")
    assert fixed.tolist() == pytest.approx([(w * xs).sum().item(), (w * ys).sum().item()], rel=1e-5)
    assert torch.isfinite(SoftArgmax2D(100.0, mask_padding=True)(heat, torch.zeros_like(valid))).all()


def test_soft_argmax_fix_is_a_model_option():
    cfg = model_config(**SMALL, soft_argmax_mask_padding=True)
    model = build_model(cfg).eval()
    torch.manual_seed(0)
    x, box = torch.randn(1, 32, 32, 32), torch.tensor([[0.2, 0.4, 0.6, 0.6]])
    mask = torch.zeros(1, 512, 512, dtype=torch.bool)
    mask[0, :256] = True
    with torch.no_grad():
        fixed = model(x, box, mask)["corners_px"]
        model.soft_argmax.mask_padding = False
        plain = model(x, box, mask)["corners_px"]
    assert (fixed[..., 1] >= 256 - 4).all()
    assert not torch.allclose(fixed, plain)


def test_depth_sampling_is_bilinear_align_corners():
    maps = torch.arange(16.0).view(1, 1, 4, 4).expand(1, 2, 4, 4).contiguous()
    coords = torch.tensor([[[1.5, 2.0], [3.0, 0.25]]])          # (x, y) in index units
    got = sample_depths(maps, coords)[0]
    assert got.tolist() == pytest.approx([2.0 * 4 + 1.5, 0.25 * 4 + 3.0])


def test_depth_head_at_the_corners_equals_sampling_its_dense_map():
    """Inference runs the depth head only at the 4 cells around each corner (DenseHeads.depths_at)."""
    from moca3d_cli.model.heads import DEPTHS, HEATMAPS, DenseHeads

    torch.manual_seed(0)
    heads = DenseHeads(8, -2.19).eval()
    for p in heads.parameters():
        p.data.normal_(0, 0.5)
    x = torch.randn(3, 8, 16, 12).contiguous(memory_format=torch.channels_last)
    coords = torch.rand(3, 8, 2) * torch.tensor([11.0, 15.0])
    # the map's corners and edges (a neighbour outside the map counts 0), cells exactly, in between
    coords[0, :4] = torch.tensor([[0.0, 0.0], [11.0, 15.0], [11.0, 0.0], [0.0, 15.0]])
    coords[1, :4] = torch.tensor([[10.5, 15.0], [11.0, 7.25], [0.0, 3.5], [4.0, 9.0]])
    coords[2, :3] = torch.tensor([[-0.5, 3.0], [11.5, 15.5], [5.0, -0.25]])      # partly off the map
    with torch.inference_mode():
        dense = heads(x)
        torch.testing.assert_close(heads.depths_at(x, coords), sample_depths(dense[DEPTHS], coords),
                                   rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(heads.heatmaps(x), dense[HEATMAPS], rtol=1e-5, atol=1e-6)


def test_box_prior_dropout_and_ablation():
    cfg = model_config(**SMALL, use_box_prior=False)
    model = build_model(cfg)
    assert not model.box_prior_proj[0].weight.requires_grad
    assert not model.box_prior_alpha_logit.requires_grad
    assert "box_prior_alpha_logit" in model.state_dict()        # same keys as with the prior
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    assert trainable == sum(p.numel() for p in build_model(model_config(**SMALL)).parameters()) - \
        sum(p.numel() for p in model.box_prior_proj.parameters()) - 1


def test_attention_on_mha_weights_equals_multihead_attention():
    from moca3d_cli.model.transformer import Keys, attention, compact_keys, key_bias

    torch.manual_seed(0)
    mha = torch.nn.MultiheadAttention(64, 4, dropout=0.15).eval()
    x, pos, ctx = torch.randn(2, 50, 64), torch.randn(1, 50, 64), torch.randn(2, 9, 64)
    pad = torch.zeros(2, 50, dtype=torch.bool)
    pad[1, 30:] = True
    qk = x + pos
    seq = lambda t: t.transpose(0, 1)  # noqa: E731  (nn.MultiheadAttention is sequence-first)
    with torch.no_grad():
        ours = attention(mha, qk, qk, x, Keys(None, key_bias(pad, x.dtype)))
        theirs = mha(seq(qk), seq(qk), seq(x), key_padding_mask=pad, need_weights=False)[0]
        assert torch.allclose(ours, seq(theirs), atol=1e-5)
        # Only the kept keys, gathered: the same outputs.
        keys = compact_keys(pad, x.dtype)
        assert keys.index is None and compact_keys(pad[1:], x.dtype).index.shape == (1, 30)  # sample 0 keeps all
        pad[0, :25] = True  # now sample 0 keeps 25, sample 1 30 keys: 30 gathered per sample
        keys = compact_keys(pad, x.dtype)
        assert keys.index.shape == (2, 30) and torch.isinf(keys.bias[0, 0, 0, 25:]).all()
        assert torch.allclose(attention(mha, qk, qk, x, keys), seq(mha(seq(qk), seq(qk), seq(x), key_padding_mask=pad,
                                                                       need_weights=False)[0]), atol=1e-5)
        assert torch.allclose(attention(mha, x, ctx, ctx), seq(mha(seq(x), seq(ctx), seq(ctx))[0]), atol=1e-5)
    # Training: the explicit-softmax path, p = 0 gives the same numbers; p > 0 drops weights.
    mha.train()
    mha.dropout = 0.0
    pad[0, :25] = False
    assert torch.allclose(attention(mha, qk, qk, x, compact_keys(pad, x.dtype)), ours, atol=1e-5)
    mha.dropout = 0.15
    assert not torch.allclose(attention(mha, qk, qk, x, compact_keys(pad, x.dtype)), ours, atol=1e-3)


def test_dropout_keep_rate_and_scale():
    from moca3d_cli.model.transformer import dropout, keep_mask

    torch.manual_seed(0)
    keep = keep_mask((1000, 1001), 0.15, "cpu")
    assert keep.shape == (1000, 1001) and abs(keep.float().mean().item() - 0.85) < 2e-3
    x = torch.ones(1000, 1000)
    out = dropout(x, 0.15, True)
    assert out.unique().tolist() == pytest.approx([0.0, 1 / 0.85])
    assert abs(out.mean().item() - 1.0) < 3e-3
    assert dropout(x, 0.15, False) is x
    # The folded forms: the same distribution as dropout then the operation.
    from moca3d_cli.model.transformer import Dropout

    drop, lin = Dropout(0.15), torch.nn.Linear(1000, 3)
    res = drop.residual(x, x)
    assert res.unique().tolist() == pytest.approx([1.0, 1 + 1 / 0.85]) and abs(res.mean().item() - 2.0) < 3e-3
    with torch.no_grad():
        lin.weight.fill_(1e-3)
        assert abs(drop.linear(lin, x).mean().item() - lin(x).mean().item()) < 3e-3
    drop.eval()
    assert torch.equal(drop.residual(x, x), 2 * x) and torch.equal(drop.linear(lin, x), lin(x))
