"""`moca3d demo`: the whole chain, quick in the default run, the full one (which must learn) as slow."""

import json

import numpy as np
import pytest

from moca3d_cli.artifacts import chain, read_manifest, sha256_file
from moca3d_cli.cli import main
from moca3d_cli.stages.pretrain_backbone import SHIPPED_WEIGHTS

KINDS = {"prepared": "prepared", "features": "features", "eval_shipped": "eval", "train": "train", "eval": "eval",
         "predict": "predict"}


def _check_chain(out):
    for name, kind in KINDS.items():
        read_manifest(out / name, kind)
    for top in ("eval", "predict"):
        rows = chain(out / top)
        assert all(r["state"] in ("complete", "fresh") for r in rows), rows
    kinds = {r["kind"] for r in chain(out / "predict")}
    assert {"predict", "train", "features", "prepared"} <= kinds
    # The backbone the features were cached with is the one predict ran (both by file checksum).
    feat = {i["role"]: i["id"] for i in read_manifest(out / "features")["inputs"]}
    pred = {i["role"]: i["id"] for i in read_manifest(out / "predict")["inputs"]}
    assert feat["backbone"] == pred["backbone"]


def test_quick_demo_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--quick"]) == 0
    printed = "".join(capsys.readouterr().out.split())          # the console wraps long paths
    assert "moca3ddemo" in printed and "baseline" in printed and str(out / "predict" / "overlay.png") in printed
    _check_chain(out)
    metrics = json.loads((out / "eval" / "metrics.json").read_text())
    assert metrics["split"] == "test" and metrics["total"]["n"] > 0
    assert metrics["baseline"]["total"]["n"] == metrics["total"]["n"]
    assert set(metrics["baselines"]) == {"box_corners", "category_size"}
    # By default the shipped demo model is scored before fine-tuning, then fine-tuned from (--init).
    assert "shipped" in printed and "fine-tuned" in printed and "category_size" in printed
    shipped = json.loads((out / "eval_shipped" / "metrics.json").read_text())
    assert shipped["total"]["n"] == metrics["total"]["n"]
    train_inputs = {i["role"]: i for i in read_manifest(out / "train")["inputs"]}
    assert "init" in train_inputs, train_inputs
    pred = json.loads((out / "predict" / "predictions.json").read_text())
    assert pred["objects"] and pred["camera"]["assumed"] is False
    for name in ("overlay.png", "heatmaps.png", "control/control.json"):
        assert (out / "predict" / name).is_file(), name
    assert main(["status", str(out / "predict")]) == 0
    # By default the demo runs the shipped pretrained backbone.
    assert sha256_file(out / "dinov3_vit_tiny.pth") == sha256_file(SHIPPED_WEIGHTS)
    # A rerun replaces the demo's own artifacts, but never a folder holding something else.
    (out / "notes.txt").write_text("mine")
    capsys.readouterr()
    assert main(["demo", "--out", str(out), "--quick"]) == 1
    assert "notes.txt" in capsys.readouterr().err and (out / "notes.txt").is_file() and (out / "eval").is_dir()


def test_quick_demo_from_scratch(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--quick", "demo.init=none"]) == 0
    printed = "".join(capsys.readouterr().out.split())
    assert "fromscratch" in printed and "beforefine" not in printed
    assert not (out / "eval_shipped").exists()
    assert "init" not in {i["role"] for i in read_manifest(out / "train")["inputs"]}


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_full_demo_learns_beyond_the_box_corner_baseline(tmp_path, seed):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--seed", str(seed)]) == 0
    _check_chain(out)
    metrics = json.loads((out / "eval" / "metrics.json").read_text())
    model, baseline = metrics["total"], metrics["baseline"]["total"]
    assert model["n"] >= 50
    # The targets on the test split (docs/demo.md has the measured values of each seed).
    assert model["pag_uv_px512"] <= 0.5 * baseline["pag_uv_px512"], (model["pag_uv_px512"], baseline["pag_uv_px512"])
    assert model["pag_d_pct"] <= 12.0, model["pag_d_pct"]
    assert model["iou3d"] >= 0.20, model["iou3d"]
    pred = json.loads((out / "predict" / "predictions.json").read_text())
    for obj in pred["objects"]:
        corners = np.asarray(obj["corners_px"])
        assert (corners[:, 0] > -0.1 * pred["width"]).all() and (corners[:, 0] < 1.1 * pred["width"]).all()
        assert (corners[:, 1] > -0.1 * pred["height"]).all() and (corners[:, 1] < 1.1 * pred["height"]).all()


def test_rerun_clears_only_demo_artifacts(tmp_path):
    from moca3d_cli.errors import MocaError
    from moca3d_cli.stages.demo import PARTS, _clear

    out = tmp_path / "demo"
    for name in PARTS:
        (out / name).mkdir(parents=True) if "." not in name else (out / name).write_text("x")
    (out / "dinov3_vit_tiny.pth.sha256").write_text("x")
    _clear(out)
    assert out.is_dir() and not any(out.iterdir())
    (out / "train").mkdir()
    (out / "mine.txt").write_text("x")
    with pytest.raises(MocaError, match="mine.txt"):
        _clear(out)
    assert (out / "train").is_dir()
