"""A metric added as one entry of metrics.METRIC_TABLE, and nothing else, reaches every view its entry
names: eval's metrics.json, metrics.csv, predictions.h5, table, plots and report.html, compare's
tables and files, the demo's table and validation's results.csv columns."""

import csv
import json

import h5py
import numpy as np
import pytest
from recipes import eval_config
from test_eval_stage import gt_lines, noisy_gt_lines
from test_train import tiny_recipe

from moca3d_cli.metrics import DEMO, EVAL, METRIC_TABLE, PLOTS, VAL, WORST, Metric
from moca3d_cli.stages.demo import _final_table
from moca3d_cli.stages.eval import report
from moca3d_cli.stages.eval.compare import run_compare
from moca3d_cli.stages.eval.evaluate import run_eval
from moca3d_cli.stages.train import read_results, run_train

# The square of PAG_uv, from the matched distances every metric is computed from.
SQUARED = Metric("pag_uv_sq_px512", "PAG_uv²", "px512²", "512-letterbox px²", False,
                 lambda e: e.uv_px512.mean(axis=1) ** 2, frozenset({EVAL, PLOTS, WORST, DEMO, VAL}),
                 paper_table=1, decimals=1)


@pytest.fixture
def squared(monkeypatch):
    monkeypatch.setitem(METRIC_TABLE, SQUARED.key, SQUARED)
    return SQUARED.key


def _eval_outputs_name_it(run, key: str) -> None:
    metrics = json.loads((run / "metrics.json").read_text())
    with h5py.File(run / "predictions.h5") as f:
        per_instance, pag = f[f"model/{key}"][()], f["model/pag_uv_px512"][()]
    np.testing.assert_allclose(per_instance, pag ** 2)
    assert metrics["total"][key] == pytest.approx(float(np.mean(pag ** 2)))
    assert f"{key}_median" in metrics["total"] and metrics["total"]["n_invalid"][key] == 0
    for block in [*metrics["datasets"].values(), *metrics["baselines"]["box_corners"]["datasets"].values()]:
        assert key in block
    with open(run / "metrics.csv", newline="") as f:
        header = next(csv.reader(f))
    assert {key, f"{key}_median", f"n_invalid_{key}"} <= set(header)
    table = (run / "table.txt").read_text()
    assert "PAG_uv²" in table and "px512²" in table
    page = (run / "report.html").read_text()
    assert "<th>PAG_uv² px512²</th>" in page and "worst by PAG_uv²" in page and "PAG_uv² " in page
    assert (run / "plots" / "error_histograms.png").stat().st_size > 0


def test_one_entry_reaches_eval_compare_and_the_demo(small_pipeline, tmp_path, capsys, squared):
    p = small_pipeline
    runs = []
    for name, lines in (("exact", gt_lines(p.prepared)), ("noisy", noisy_gt_lines(p.prepared, 4.0, 1.1))):
        pred = tmp_path / f"{name}.jsonl"
        pred.write_text("\n".join(lines) + "\n")
        run_eval(eval_config(), p.prepared, tmp_path / name, predictions=pred)
        runs.append(tmp_path / name)
    _eval_outputs_name_it(runs[1], squared)
    capsys.readouterr()

    texts = run_compare(runs, tmp_path / "cmp")
    printed = capsys.readouterr().out
    assert "Table 1: Projected corners: PAG_uv² (px512²) ↓" in printed
    noisy = json.loads((runs[1] / "metrics.json").read_text())["total"][squared]
    assert f"| {noisy:.1f} |" in texts["compare.md"] or f"| <u>{noisy:.1f}</u> |" in texts["compare.md"]
    assert "PAG_uv² (px512²) ↓" in texts["report.html"] and "PAG\\_uv²" in texts["compare.tex"]
    header = texts["compare.csv"].splitlines()[0].split(",")
    assert header.index(squared) == header.index("iou3d") + 1      # in the table's order (an entry added last)

    metrics = json.loads((runs[1] / "metrics.json").read_text())
    demo = report.render(_final_table(metrics, None, {"eval": 1.0}))
    assert "PAG_uv² px512² ↓" in demo and f"{metrics['total'][squared]:.3f}" in demo


def test_one_entry_reaches_validation_columns(small_pipeline, tmp_path, squared):
    p = small_pipeline
    out = tmp_path / "run"
    run_train(tiny_recipe(p.channels, epochs=1), p.prepared, p.features, out)
    row = read_results(out / "results.csv")[0]
    for weights in ("ema", "online"):
        squared_mean, mean = float(row[f"val_{squared}_{weights}"]), float(row[f"val_pag_uv_px512_{weights}"])
        assert np.isfinite(squared_mean) and squared_mean >= mean ** 2 * (1 - 1e-9)     # the mean of squares
