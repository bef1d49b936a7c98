"""`moca3d demo key=value ...`: overrides reach the stages; a bad one stops the demo before it writes."""

from __future__ import annotations

import csv

import pytest
import torch

from moca3d_cli.cli import main


@pytest.mark.parametrize("override, named", [("fit.epochs=3", "unknown section 'fit' (valid: demo, prepare, eval"),
                                             ("demo.imagez=30", "demo.imagez"),
                                             ("train.epochs=many", "train.epochs")])
def test_a_bad_override_is_one_line_and_writes_nothing(tmp_path, capsys, override, named):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--quick", override]) == 1
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("seed", ["1000", "-1"])
def test_a_seed_of_the_backbone_scenes_is_refused(tmp_path, capsys, seed):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--quick", "--seed", seed]) == 1
    err = capsys.readouterr().err
    assert f"--seed {seed}" in err and "0..999" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_overrides_reach_the_stages(tmp_path, one_thread):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--quick", "--quiet", "train.epochs=1", "demo.backbone=random",
                 "demo.backbone_depth=1", "eval.batch_size=16"]) == 0
    with open(out / "train" / "results.csv") as f:
        assert len(list(csv.DictReader(f))) == 1
    backbone = torch.load(out / "dinov3_vit_tiny.pth", map_location="cpu", weights_only=True)
    assert {k.split(".")[1] for k in backbone if k.startswith("blocks.")} == {"0"}
