"""The shipped demo model: the file and its report, and the command that makes it (`--quick` here)."""

import json

import pytest
import torch

from moca3d_cli.cli import main
from moca3d_cli.errors import MocaError
from moca3d_cli.model import load_model
from moca3d_cli.stages.demo_model import SHIPPED_REPORT, SHIPPED_WEIGHTS, shipped_model
from moca3d_cli.stages.pretrain_backbone import SHIPPED_REPORT as BACKBONE_REPORT
from moca3d_cli.stages.pretrain_backbone import sha256_file
from moca3d_cli.stages.train import load_recipe

# The shipped file's checksum, written here by hand: a changed file must change this line too.
SHIPPED_SHA256 = "05606561d4fd65cfe45ea24ce6b41e895afebc6bf6fcb79162a330847b94e25f"


def test_the_shipped_model_is_the_recorded_file_and_is_the_demo_recipes_network():
    assert sha256_file(SHIPPED_WEIGHTS) == SHIPPED_SHA256 == json.loads(SHIPPED_REPORT.read_text())["sha256"]
    assert SHIPPED_WEIGHTS.stat().st_size <= 5 * 1024 * 1024
    path, info = shipped_model()
    assert info["command"].startswith("moca3d train-demo-model") and info["data"]["seed"] >= 1000
    assert info["backbone_sha256"] == json.loads(BACKBONE_REPORT.read_text())["sha256"]
    assert info["cpu"] and len(info["history"]) >= 1 and info["train_cpu_s"] > 0
    model = load_model(path)
    demo = load_recipe("demo").model
    assert (model.config.input_size, model.config.patch_size, model.config.heatmap_size) == \
        (demo.input_size, demo.patch_size, demo.heatmap_size)
    grid = demo.input_size // demo.patch_size
    out = model(torch.zeros(1, demo.feature_channels, grid, grid), torch.tensor([[0.3, 0.3, 0.6, 0.7]]),
                torch.zeros(1, demo.input_size, demo.input_size, dtype=torch.bool))
    assert out["corners_px"].shape == (1, 8, 2) and torch.isfinite(out["depths_virtual"]).all()


def test_a_changed_shipped_model_is_refused(tmp_path, monkeypatch):
    import moca3d_cli.stages.demo_model as dm

    copy = tmp_path / "demo_model.safetensors"
    data = bytearray(SHIPPED_WEIGHTS.read_bytes())
    data[len(data) // 2] ^= 0xFF
    copy.write_bytes(bytes(data))
    (tmp_path / "demo_model.json").write_text(SHIPPED_REPORT.read_text())
    monkeypatch.setattr(dm, "SHIPPED_WEIGHTS", copy)
    monkeypatch.setattr(dm, "SHIPPED_REPORT", tmp_path / "demo_model.json")
    with pytest.raises(MocaError, match="demo_model.safetensors: sha256"):
        dm.shipped_model()


def test_quick_reproduction_runs_end_to_end_and_resumes(tmp_path, capsys, one_thread):
    out = tmp_path / "dm"
    assert main(["train-demo-model", "--out", str(out), "--quick"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["sha256"] == sha256_file(out / "demo_model.safetensors")
    assert report["command"] == f"moca3d train-demo-model --out {out} --quick"
    assert report["history"] and float(report["history"][0]["cpu_s"]) > 0
    # Not over a finished run by accident; with --resume a finished run is exported again, not retrained.
    assert main(["train-demo-model", "--out", str(out), "--quick"]) == 1
    assert "--resume" in capsys.readouterr().err
    assert main(["train-demo-model", "--out", str(out), "--quick", "--resume"]) == 0
    assert json.loads((out / "report.json").read_text())["history"] == report["history"]
    # One more epoch on --resume trains on from the last state.
    assert main(["train-demo-model", "--out", str(out), "--quick", "--resume", "train.epochs=2"]) == 0
    assert len(json.loads((out / "report.json").read_text())["history"]) == 2


def test_the_demo_seeds_are_refused(tmp_path, capsys):
    assert main(["train-demo-model", "--out", str(tmp_path / "x"), "--quick", "demo_model.seed=7"]) == 1
    assert "must be >= 1000" in capsys.readouterr().err
