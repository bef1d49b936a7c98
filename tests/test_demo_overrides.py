"""`moca3d demo key=value ...`: overrides reach the stages; a bad one stops the demo before it writes."""

from __future__ import annotations

import csv

import pytest
import torch
import yaml

from moca3d_cli.artifacts import read_manifest
from moca3d_cli.cli import main
from moca3d_cli.commands import COMMANDS


@pytest.mark.parametrize("override, named", [("fit.epochs=3", "unknown section 'fit' (valid: prepare, features, model"),
                                             ("demo.imagez=30", "demo.imagez"),
                                             ("train.epochs=many", "train.epochs"),
                                             ("serve.port=1", "this command reads prepare, features")])
def test_a_bad_override_is_one_line_and_writes_nothing(tmp_path, capsys, override, named):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--quick", override]) == 1
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


@pytest.mark.parametrize("section", COMMANDS["demo"].sections)
def test_every_section_the_table_lists_is_read_and_checked(tmp_path, capsys, section):
    # each section of COMMANDS["demo"] is loaded from the recipe with its overrides: an unknown key in any
    # of them is refused before anything is written
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--quick", f"{section}.no_such_key=1"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"unknown key '{section}.no_such_key'" in err[0], err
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
    assert main(["demo", "--out", str(out), "--quick", "--quiet", "--seed", "3", "train.epochs=1",
                 "demo.backbone=random", "demo.backbone_depth=1", "eval.batch_size=16", "features.compression=gzip",
                 "predict.ignore_exif=true"]) == 0
    with open(out / "train" / "results.csv") as f:
        assert len(list(csv.DictReader(f))) == 1
    backbone = torch.load(out / "dinov3_vit_tiny.pth", map_location="cpu", weights_only=True)
    assert {k.split(".")[1] for k in backbone if k.startswith("blocks.")} == {"0"}
    assert read_manifest(out / "features", "features")["params"]["compression"] == "gzip"
    assert read_manifest(out / "predict", "predict")["params"]["exif"] is False
    # --seed seeds the training too (train.seed, under the overrides)
    assert yaml.safe_load((out / "train" / "config.yaml").read_text())["train"]["seed"] == 3
