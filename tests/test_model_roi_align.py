"""roi_align against a direct, scalar bilinear computation of torchvision's definition."""

import math

import pytest
import torch

from moca3d_cli.model import roi_align


def _bilinear(fmap, y, x):
    H, W = fmap.shape
    if y < -1.0 or y > H or x < -1.0 or x > W:
        return 0.0
    y, x = max(y, 0.0), max(x, 0.0)
    y0, x0 = int(math.floor(y)), int(math.floor(x))
    if y0 >= H - 1:
        y0 = y1 = H - 1
        y = float(y0)
    else:
        y1 = y0 + 1
    if x0 >= W - 1:
        x0 = x1 = W - 1
        x = float(x0)
    else:
        x1 = x0 + 1
    ly, lx = y - y0, x - x0
    return ((1 - ly) * (1 - lx) * fmap[y0, x0] + (1 - ly) * lx * fmap[y0, x1]
            + ly * (1 - lx) * fmap[y1, x0] + ly * lx * fmap[y1, x1])


def naive_roi_align(features, rois, out, scale, ratio, aligned):
    K, C = rois.shape[0], features.shape[1]
    result = torch.zeros(K, C, out, out, dtype=torch.float64)
    off = 0.5 if aligned else 0.0
    for k in range(K):
        b, x1, y1, x2, y2 = rois[k].tolist()
        sx, sy = x1 * scale - off, y1 * scale - off
        w, h = x2 * scale - off - sx, y2 * scale - off - sy
        if not aligned:
            w, h = max(w, 1.0), max(h, 1.0)
        gh = ratio if ratio > 0 else math.ceil(h / out)
        gw = ratio if ratio > 0 else math.ceil(w / out)
        for c in range(C):
            fmap = features[int(b), c].double()
            for i in range(out):
                for j in range(out):
                    acc = 0.0
                    for iy in range(gh):
                        y = sy + i * h / out + (iy + 0.5) * h / out / gh
                        for ix in range(gw):
                            x = sx + j * w / out + (ix + 0.5) * w / out / gw
                            acc += float(_bilinear(fmap, y, x))
                    result[k, c, i, j] = acc / max(gh * gw, 1)
    return result


@pytest.mark.parametrize("aligned", [True, False])
@pytest.mark.parametrize("ratio", [2, -1])
def test_matches_direct_bilinear(aligned, ratio):
    g = torch.Generator().manual_seed(0)
    features = torch.randn(2, 3, 9, 11, generator=g)
    # boxes in input pixels (spatial_scale 1/4): inside, crossing the border, outside, tiny
    rois = torch.tensor([[0, 4.0, 6.0, 30.0, 25.0], [1, -6.0, -3.0, 12.0, 40.0],
                         [0, 38.0, 30.0, 60.0, 50.0], [1, 10.0, 10.0, 10.5, 11.0]])
    got = roi_align(features, rois, 3, spatial_scale=0.25, sampling_ratio=ratio, aligned=aligned)
    want = naive_roi_align(features, rois, 3, 0.25, ratio, aligned)
    assert got.shape == (4, 3, 3, 3)
    assert torch.allclose(got.double(), want, atol=1e-5)


def test_linear_ramp_is_reproduced_at_bin_centres():
    H = W = 16
    ys, xs = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    ramp = (2 * xs + 3 * ys + 1)[None, None]
    box = [torch.tensor([[2.0, 3.0, 9.0, 10.0]])]               # list-of-boxes form, feature coordinates
    got = roi_align(ramp, box, 7, spatial_scale=1.0, sampling_ratio=2, aligned=True)[0, 0]
    centres = torch.arange(7) + 0.5                             # bins of one cell, shifted by −0.5
    expect = 2 * (2.0 - 0.5 + centres)[None, :] + 3 * (3.0 - 0.5 + centres)[:, None] + 1
    assert torch.allclose(got, expect, atol=1e-5)


def test_gradient_flows_to_features():
    features = torch.randn(1, 2, 6, 6, dtype=torch.float64, requires_grad=True)
    rois = torch.tensor([[0, 0.7, 1.2, 4.1, 5.3]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda f: roi_align(f, rois, 2, 1.0, 2, True), (features,))


def test_bf16_features_keep_float32_sample_positions():
    g = torch.Generator().manual_seed(1)
    features = torch.randn(1, 4, 32, 32, generator=g)
    rois = torch.tensor([[0, 401.3, 377.9, 509.1, 497.6]])       # 512-frame pixels, scale 1/16
    ref = roi_align(features, rois, 7, 1 / 16, 2, True)
    low = roi_align(features.bfloat16(), rois, 7, 1 / 16, 2, True)
    assert low.dtype == torch.bfloat16
    assert torch.allclose(low.float(), ref, atol=0.03)  # bf16 positions: errors ≈ 0.16
