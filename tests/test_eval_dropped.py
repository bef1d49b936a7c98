"""eval when the documented rule drops values (issue 32): a prediction with a 1e300 corner is left out of the means
without numpy RuntimeWarning spam, and a metric whose every value was dropped reads "n/a (all dropped)" in the
table, never 0 or a bare dash."""

import io
import json
import math
import warnings

from rich.console import Console
from test_eval_stage import gt_lines

from moca3d_cli.cli import main
from moca3d_cli.metrics import METRICS
from moca3d_cli.stages.eval.report import table


def test_a_1e300_corner_is_dropped_without_runtime_warnings(small_pipeline, tmp_path):
    lines = [json.loads(line) for line in gt_lines(small_pipeline.prepared)]
    lines[0]["corners_px"][0] = [1e300, 1e300]
    preds = tmp_path / "preds.jsonl"
    preds.write_text("".join(json.dumps(rec) + "\n" for rec in lines))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["eval", "--prepared", str(small_pipeline.prepared), "--predictions", str(preds),
                     "--out", str(tmp_path / "ev")]) == 0
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)], [str(w.message) for w in caught]
    metrics = json.loads((tmp_path / "ev" / "metrics.json").read_text())
    assert metrics["total"]["n_invalid"]["pag_uv_px512"] == 1


def test_a_metric_whose_every_value_was_dropped_reads_n_a():
    block = {"n": 3, "n_missed": 0, **{k: 1.0 for k in METRICS}, "nhd_le_0.1": 0.5,
             "n_invalid": {k: 0 for k in METRICS}}
    dead = {**block, "pag_d_pct": math.nan, "depth_abs_m": math.nan,
            "n_invalid": {**block["n_invalid"], "pag_d_pct": 3, "depth_abs_m": 3}}
    buf = io.StringIO()
    Console(file=buf, width=250, color_system=None).print(table("t", {"datasets": {"A": dead}, "total": dead}))
    text = buf.getvalue()
    assert text.count("n/a (all dropped)") == 4, text
