"""`moca3d eval`: predictions files (GT-derived, malformed), a checkpoint on cached features, the artifact."""

import csv
import json

import h5py
import numpy as np
import pytest
import torch
from recipes import eval_config, model_config

from moca3d_cli.artifacts import read_manifest
from moca3d_cli.cli import main
from moca3d_cli.data.samples import read_samples
from moca3d_cli.metrics import METRICS
from moca3d_cli.model import build_model, save_checkpoint
from moca3d_cli.stages.eval.evaluate import BASELINE, run_eval


def gt_lines(prepared, form="corners"):
    s = read_samples(prepared, split="test")
    lb = s.letterbox.astype(np.float64)
    corners_px = (s.corners_norm * s.letterbox_px - lb[:, None, 1:3]) / lb[:, None, 0:1]
    lines = []
    for i in range(len(s)):
        rec = {"ann_id": int(s.ann_id[i])}
        if form == "corners":
            rec.update(corners_px=corners_px[i].tolist(), depths_m=s.depth_m[i].astype(float).tolist(), score=0.9)
        else:
            rec["bbox3d_cam"] = s.bbox3d_cam[i].astype(float).tolist()
        lines.append(json.dumps(rec))
    return lines


def noisy_gt_lines(prepared, sigma_px: float, depth_factor: float, seed: int = 0) -> list[str]:
    """gt_lines with Gaussian noise on the corners (original px) and every depth scaled by depth_factor."""
    rng = np.random.default_rng(seed)
    lines = []
    for line in gt_lines(prepared):
        rec = json.loads(line)
        rec["corners_px"] = (np.array(rec["corners_px"]) + rng.normal(0, sigma_px, (8, 2))).tolist()
        rec["depths_m"] = (np.array(rec["depths_m"]) * depth_factor).tolist()
        lines.append(json.dumps(rec))
    return lines


@pytest.mark.parametrize("form", ["corners", "bbox3d"])
def test_gt_predictions_score_zero_error(small_pipeline, tmp_path, form):
    p = small_pipeline
    pred = tmp_path / "pred.jsonl"
    pred.write_text("\n".join(gt_lines(p.prepared, form)) + "\n\n")
    out = tmp_path / "eval"
    metrics = run_eval(eval_config(), p.prepared, out, predictions=pred)

    total = metrics["total"]
    n_test = int((read_samples(p.prepared).split == "test").sum())
    assert total["n"] == n_test == sum(b["n"] for b in metrics["datasets"].values())
    for key in ("pag_uv_px512", "pag_uv_px", "pag_d_pct", "depth_abs_m", "nhd", "nhd_sum"):
        assert total[key] == pytest.approx(0.0, abs=2e-3), key
    assert total["iou3d"] == pytest.approx(1.0, abs=1e-3)
    assert total["nhd_le_0.05"] == 1.0 and total["iou3d_invalid"] == 0
    assert json.loads((out / "metrics.json").read_text()) == metrics
    manifest = read_manifest(out, "eval")
    assert {i["role"] for i in manifest["inputs"]} == {"prepared", "predictions"}
    assert manifest["params"]["split"] == "test"


def test_artifact_contents_and_baseline(small_pipeline, tmp_path):
    p = small_pipeline
    pred = tmp_path / "pred.jsonl"
    pred.write_text("\n".join(gt_lines(p.prepared)) + "\n")
    out = tmp_path / "eval"
    assert main(["--quiet", "eval", "--predictions", str(pred), "--prepared", str(p.prepared), "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    for block in [metrics["total"], *metrics["datasets"].values()]:
        assert {"n", *METRICS, "nhd_le_0.1", "pag_uv_px512_median", "iou3d_zero_frac"} <= set(block)
    base = metrics["baseline"]["total"]
    assert base["pag_uv_px512"] > 1.0 and base["iou3d"] == 0.0 and np.isfinite(base["nhd"])
    with open(out / "metrics.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert {(r["predictor"], r["dataset"]) for r in rows} >= {("model", "TOTAL"), (BASELINE, "TOTAL")}
    with h5py.File(out / "predictions.h5") as f:
        n = metrics["total"]["n"]
        assert f["ann_id"].shape == (n,) and f["gt_bbox3d_cam"].shape == (n, 8, 3)
        assert f["model/pred_corners_px512"].shape == (n, 8, 2) and f["model/match_uv"].shape == (n, 8)
        assert f["model/pred_cuboid_cam"].shape == (n, 8, 3) and f[f"{BASELINE}/iou3d"].shape == (n,)
    assert (out / "plots" / "error_histograms.png").stat().st_size > 0
    assert (out / "plots" / "per_dataset.png").stat().st_size > 0
    assert "TOTAL" in (out / "table.txt").read_text()


def _tiny_checkpoint(path, channels):
    torch.manual_seed(0)
    cfg = model_config(feature_channels=channels, d_model=32, nhead=2, encoder_layers=1, decoder_layers=1,
                       dim_feedforward=64, heatmap_size=64)
    return save_checkpoint(path, build_model(cfg).eval(), cfg)


def test_checkpoint_on_features_is_deterministic(small_pipeline, tmp_path, capsys):
    p = small_pipeline
    ckpt = _tiny_checkpoint(tmp_path / "tiny.safetensors", p.channels)
    results = []
    for name in ("a", "b"):
        out = tmp_path / name
        rc = main(["eval", "--checkpoint", str(ckpt), "--features", str(p.features), "--prepared", str(p.prepared),
                   "--out", str(out), "--device", "cpu", "eval.batch_size=7"])
        assert rc == 0
        results.append(json.loads((out / "metrics.json").read_text()))
    printed = capsys.readouterr().out
    assert "TOTAL" in printed and "PAG_uv" in printed
    assert results[0]["datasets"] == results[1]["datasets"] and results[0]["total"] == results[1]["total"]
    total = results[0]["total"]
    assert total["n"] == int((read_samples(p.prepared).split == "test").sum())
    assert total["pag_uv_px512"] > 0 and 0.0 <= total["iou3d"] <= 1.0
    manifest = read_manifest(tmp_path / "a", "eval")
    assert {i["role"] for i in manifest["inputs"]} == {"prepared", "checkpoint", "features"}


def test_one_split_of_sources_and_bad_datasets(small_pipeline, tmp_path, capsys):
    p = small_pipeline
    pred = tmp_path / "pred.jsonl"
    s = read_samples(p.prepared, split="test")
    keep = sorted(set(s.dataset.tolist()))[0]
    lines = [ln for ln, d in zip(gt_lines(p.prepared), s.dataset, strict=True) if d == keep]
    pred.write_text("\n".join(lines) + "\n")
    metrics = run_eval(eval_config(datasets=[keep]), p.prepared, tmp_path / "one", predictions=pred)
    assert list(metrics["datasets"]) == [keep] and metrics["total"]["n"] == len(lines)
    rc = main(["eval", "--predictions", str(pred), "--prepared", str(p.prepared), "--out", str(tmp_path / "x"),
               "eval.datasets=[Nope]"])
    assert rc == 1 and "eval.datasets names 'Nope'" in capsys.readouterr().err


def _malformed(lines):
    rec = json.loads(lines[1])
    wrong_shape = dict(rec, corners_px=rec["corners_px"][:7])
    nan_depth = json.dumps(dict(rec, depths_m=[float("nan")] * 8))
    no_id = {k: v for k, v in rec.items() if k != "ann_id"}
    return {
        "bad JSON": (lines[:1] + ['{"ann_id": 3, "corners_px": [[1, 2]'] + lines[2:], "line 2", "not valid JSON"),
        "missing ann_id": (lines[:1] + [json.dumps(no_id)] + lines[2:], "line 2 field 'ann_id'", "missing"),
        "wrong shape": (lines[:1] + [json.dumps(wrong_shape)] + lines[2:], "line 2 field 'corners_px'", "8 × 2"),
        "NaN": (lines[:1] + [nan_depth] + lines[2:], "line 2 field 'depths_m'", "NaN"),
        "duplicate": (lines + [lines[0]], f"line {len(lines) + 1} field 'ann_id'", "already predicted on line 1"),
        "missing annotation": (lines[1:], "no prediction for 1 of", "first: ann_id"),
        "unknown id": (lines + [json.dumps(dict(rec, ann_id=987654321))], f"line {len(lines) + 1}", "987654321"),
        "not an object": (lines[:1] + ["[1, 2]"] + lines[2:], "line 2", "expected a JSON object"),
        "id too large": (lines[:1] + [json.dumps(dict(rec, ann_id=2 ** 70))] + lines[2:], "line 2 field 'ann_id'",
                         "expected an integer"),
        "both forms": (lines[:1] + [json.dumps(dict(rec, bbox3d_cam=[[0, 0, 1]] * 8))] + lines[2:], "line 2",
                       "not both"),
    }


def test_malformed_predictions_are_one_line_errors(small_pipeline, tmp_path, capsys):
    p = small_pipeline
    lines = gt_lines(p.prepared)
    for name, (content, where, what) in _malformed(lines).items():
        pred = tmp_path / "bad.jsonl"
        pred.write_text("\n".join(content) + "\n")
        out = tmp_path / "eval"
        rc = main(["eval", "--predictions", str(pred), "--prepared", str(p.prepared), "--out", str(out)])
        err = capsys.readouterr().err.strip()
        assert rc == 1, name
        assert len(err.splitlines()) == 1 and str(pred) in err and where in err and what in err, (name, err)
        assert not out.exists() and sorted(x.name for x in tmp_path.iterdir()) == ["bad.jsonl"], name


def test_usage_errors(small_pipeline, tmp_path, capsys):
    p = small_pipeline
    pred = tmp_path / "pred.jsonl"
    pred.write_text("\n".join(gt_lines(p.prepared)) + "\n")
    cases = [(["--prepared", str(p.prepared)], "one of the two"),
             (["--predictions", str(pred), "--checkpoint", str(pred), "--features", str(p.features),
               "--prepared", str(p.prepared)], "one of the two"),
             (["--checkpoint", str(pred), "--prepared", str(p.prepared)], "go together"),
             (["--predictions", str(pred), "--prepared", str(p.prepared), "--split", "nosuch"],
              "no samples in split 'nosuch'"),
             (["--predictions", str(pred), "--prepared", str(p.features)], "expected 'prepared'")]
    for args, message in cases:
        rc = main(["eval", *args, "--out", str(tmp_path / "eval")])
        err = capsys.readouterr().err
        assert rc == 1 and message in err, (args, err)
        assert not (tmp_path / "eval").exists()
    out = tmp_path / "done"
    assert main(["-q", "eval", "--predictions", str(pred), "--prepared", str(p.prepared), "--out", str(out)]) == 0
    assert main(["-q", "eval", "--predictions", str(pred), "--prepared", str(p.prepared), "--out", str(out)]) == 1
    assert "already exists" in capsys.readouterr().err
    assert main(["-q", "eval", "--predictions", str(pred), "--prepared", str(p.prepared), "--out", str(out),
                 "--overwrite"]) == 0


@pytest.mark.slow
def test_torchrun_two_processes_count_each_instance_once(small_pipeline, tmp_path):
    """`torchrun --nproc-per-node 2 moca3d eval` (gloo on the CPU) gives the single-process numbers."""
    import os
    import subprocess
    import sys

    p = small_pipeline
    ckpt = _tiny_checkpoint(tmp_path / "tiny.safetensors", p.channels)
    args = ["eval", "--checkpoint", str(ckpt), "--features", str(p.features), "--prepared", str(p.prepared),
            "--device", "cpu", "eval.batch_size=3"]
    assert main([*args, "--out", str(tmp_path / "single")]) == 0
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "moca3d_cli.cli", *args, "--out", str(tmp_path / "ddp")]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    single = json.loads((tmp_path / "single" / "metrics.json").read_text())
    ddp = json.loads((tmp_path / "ddp" / "metrics.json").read_text())
    assert ddp["total"]["n"] == single["total"]["n"]
    for key in METRICS:
        assert ddp["total"][key] == pytest.approx(single["total"][key], rel=1e-6, abs=1e-9), key
