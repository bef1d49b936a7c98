"""benchmarks/iou3d_budget.py on a real eval run of noisy GT predictions: each row is scored as
`moca3d eval` scores it, and the ground-truth rows behave as the table's reading of them needs."""

import importlib.util

import numpy as np
from conftest import ROOT
from recipes import eval_config
from test_eval_stage import noisy_gt_lines

from moca3d_cli.console import set_quiet
from moca3d_cli.stages.eval.evaluate import run_eval


def test_budget_rows(small_pipeline, tmp_path):
    p = small_pipeline
    pred = tmp_path / "noisy.jsonl"
    pred.write_text("\n".join(noisy_gt_lines(p.prepared, 3.0, 1.15)) + "\n")
    set_quiet(True)
    try:
        metrics = run_eval(eval_config(), p.prepared, tmp_path / "eval", predictions=pred)
    finally:
        set_quiet(False)
    spec = importlib.util.spec_from_file_location("iou3d_budget", ROOT / "benchmarks" / "iou3d_budget.py")
    budget = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(budget)
    rows = dict(budget.main([str(tmp_path / "eval"), str(p.prepared)]))
    scored = rows["model (as scored)"]
    assert scored["n"] == metrics["total"]["n"]
    assert np.isclose(scored["iou3d"], metrics["total"]["iou3d"])
    assert np.isclose(scored["pag_uv_px512"], metrics["total"]["pag_uv_px512"])
    assert rows["GT uv, GT depth"]["iou3d"] > 0.95
    # the 15 % depth scale was what cost the IoU: with GT depths it comes back, with GT uv it does not
    assert rows["model uv, GT depth"]["iou3d"] > 2 * rows["GT uv, model depth"]["iou3d"]
    per_box = [rows[f"GT uv, depth x(1±{e:.0%}) per box"]["iou3d"] for e in budget.DEPTH_ERRORS]
    assert per_box == sorted(per_box, reverse=True) and per_box[-1] < 0.5 * per_box[0]
