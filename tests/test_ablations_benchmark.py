"""benchmarks/ablations.py end to end on a tiny budget, so the script cannot rot."""

import importlib.util
import math

import pytest
from conftest import ROOT


@pytest.fixture(scope="module")
def ablations():
    spec = importlib.util.spec_from_file_location("ablations", ROOT / "benchmarks" / "ablations.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_schedule_spends_the_budget(ablations):
    assert ablations.schedule(12288) == ["train.epochs=24", "train.epoch_length=512"]
    assert ablations.schedule(100) == ["train.epochs=1", "train.epoch_length=100"]


def test_quick_trains_and_scores_the_three_variants(ablations, tmp_path, one_thread, capsys):
    rows = ablations.main(["--quick", "--images", "40", "--budget-samples", "16", "--out", str(tmp_path)])
    assert [name for name, _, _ in rows] == ["MoCA3D", "MoCA3D w/o box prior", "direct regression"]
    assert [paper for _, paper, _ in rows] == [(16.05, 10.83, 0.3768), (16.35, 10.88, 0.3736), (17.38, 14.89, 0.3064)]
    for _, _, r in rows:
        assert r["n"] == rows[0][2]["n"] > 0
        assert all(math.isfinite(r[k]) for k in ("pag_uv_px512", "pag_d_pct", "iou3d", "train_s"))
    moca, no_prior, direct = (r for _, _, r in rows)
    # the box prior is a gate with a handful of weights; the direct head swaps the heatmap decoder out
    assert 0 < moca["params_m"] - no_prior["params_m"] < 0.01 and direct["params_m"] != moca["params_m"]
    for name in ("MoCA3D", "MoCA3D_wo_box_prior", "direct_regression"):
        config = (tmp_path / name / "train" / "config.yaml").read_text()
        assert "epoch_length: 16" in config and "seed: 0" in config
    assert "use_box_prior: false" in (tmp_path / "MoCA3D_wo_box_prior" / "train" / "config.yaml").read_text()
    assert "head: direct" in (tmp_path / "direct_regression" / "train" / "config.yaml").read_text()
    out = capsys.readouterr().out
    assert "Table 4 in miniature (REDUCED)" in out and "16.05" in out
