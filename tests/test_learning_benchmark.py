"""benchmarks/learning.py: where a curve flattens, the exact patch resampling, and (slow) the study end to end."""

import importlib.util

import pytest
from conftest import ROOT


@pytest.fixture(scope="module")
def learning():
    spec = importlib.util.spec_from_file_location("learning", ROOT / "benchmarks" / "learning.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_a_curve_flattens_where_it_stays_near_its_final_value(learning):
    samples = [512, 1024, 1536, 2048, 2560]
    assert learning.flattens_at(samples, [100.0, 40.0, 12.0, 10.5, 10.0]) == 1536
    assert learning.flattens_at(samples, [100.0, 80.0, 60.0, 40.0, 10.0]) == 2560
    assert learning.summary(samples, [0.0, 0.1, 0.3, 0.2, 0.25], "val_iou3d_ema")["best"] == 0.3


def test_a_resampled_patch_kernel_sees_the_resized_picture_exactly(learning):
    import torch

    rng = torch.Generator().manual_seed(0)
    w32 = torch.randn(5, 3, 32, 32, generator=rng)
    image256 = torch.randn(1, 3, 64, 64, generator=rng)
    up = image256.repeat_interleave(2, -1).repeat_interleave(2, -2)          # the same picture at twice the size
    w16 = learning.resampled_patch_embedding(w32, 16)
    assert torch.allclose(torch.nn.functional.conv2d(image256, w16, stride=16),
                          torch.nn.functional.conv2d(up, w32, stride=32), atol=1e-4)
    image512 = torch.randn(1, 3, 128, 128, generator=rng)
    down = torch.nn.functional.avg_pool2d(image512, 2)
    w_up = learning.resampled_patch_embedding(w16, 32)
    assert torch.allclose(torch.nn.functional.conv2d(image512, w_up, stride=32),
                          torch.nn.functional.conv2d(down, w16, stride=16), atol=1e-4)
    with pytest.raises(ValueError):
        learning.resampled_patch_embedding(w32, 24)


@pytest.mark.slow
def test_quick_study_trains_two_resolutions_and_plots(learning, tmp_path, one_thread):
    png = tmp_path / "curves.png"
    study = learning.main(["--quick", "--out", str(tmp_path / "run"), "--png", str(png)])
    (block,) = study.values()
    assert set(block["variants"]) == {"cells16_tokens32_512", "cells4_tokens16_256"}
    assert set(block["baselines"]) == {"box_corners", "category_size"}
    assert all(r["cpu_s_per_sample"] > 0 for r in block["variants"].values())
    assert png.is_file() and png.with_suffix(".json").is_file()
