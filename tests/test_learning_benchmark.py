"""benchmarks/learning.py: where a curve flattens, and (slow) the script end to end on a tiny budget."""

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


@pytest.mark.slow
def test_quick_trains_both_backbones_and_plots(learning, tmp_path, one_thread):
    png = tmp_path / "curves.png"
    report = learning.main(["--quick", "--out", str(tmp_path / "run"), "--png", str(png)])
    assert set(report) == {"pretrained", "random"} and png.is_file() and png.with_suffix(".json").is_file()
