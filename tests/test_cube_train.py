"""MoCA3D-Cube through the stages: `train.task: cube` from a MoCA3D checkpoint, resume, and eval."""

import json

import numpy as np
import pytest
import torch
from recipes import eval_config, model_config, section
from safetensors.torch import load_file

from moca3d_cli.artifacts import read_manifest
from moca3d_cli.config.model import CubeConfig
from moca3d_cli.errors import MocaError
from moca3d_cli.model import (
    MoCA3DCube,
    build_model,
    load_cube_model,
    load_model,
    read_metadata,
    save_checkpoint,
)
from moca3d_cli.stages.eval.evaluate import CUBE, run_eval
from moca3d_cli.stages.train import load_recipe, read_results, resume_recipe, run_train


def tiny_net(channels, seed=0):
    torch.manual_seed(seed)
    return build_model(model_config(feature_channels=channels, d_model=16, nhead=1, encoder_layers=1, decoder_layers=1,
                                    dim_feedforward=32, heatmap_size=64))


def tiny_moca(path, channels, seed=0):
    """A random tiny MoCA3D written as a `moca3d train` checkpoint would be."""
    return save_checkpoint(path, tiny_net(channels, seed))


def cube_overrides(**extra):
    # One optimizer step of 2 micro-batches per epoch: enough to check the plumbing.
    over = {"train.epochs": 2, "train.epoch_length": 8, "train.batch_size": 4, "train.effective_batch_size": 8,
            "train.warmup_epochs": 1, "train.num_workers": 0, "train.val_samples": 6, "train.val_batch_size": 6,
            "train.ema_decay": 0.9, "train.seed": 0, "train.device": "cpu", "train.lr": 1e-3,
            "cube.roi_channels": 8, "cube.hidden": 16, "model.dropout": 0.0, "aug.noise_start_epoch": 1}
    over.update(extra)
    return [f"{k}={v}" for k, v in over.items()]


def test_cube_recipe_trains_from_a_checkpoint_and_evaluates(small_pipeline, tmp_path):
    p = small_pipeline
    init = tiny_moca(tmp_path / "moca.safetensors", p.channels)
    out = tmp_path / "cube"
    run_train(load_recipe("moca3d_cube", cube_overrides()), p.prepared, p.features, out, init=init)

    rows = read_results(out / "results.csv")
    assert len(rows) == 2
    for col in ("loss", "loss_center", "loss_size", "loss_rotation", "loss_chamfer", "uncertainty",
                "val_cube_iou3d_online", "val_cube_nhd_online", "val_iou3d_online", "val_pag_uv_px512_ema"):
        assert np.isfinite(float(rows[-1][col])), col
    # The architecture is the checkpoint's (the recipe's model: section has training settings only).
    config = resume_recipe(out)
    assert config.model.d_model == 16 and config.train.task == "cube"
    manifest = read_manifest(out, "train")
    assert {i["role"] for i in manifest["inputs"]} == {"prepared", "features", "init"}
    assert "val_cube_iou3d" in manifest["stats"]["best"]
    # MoCA3D at 2 % of the adapter's learning rate; the adapter's weights beside the reference keys.
    state = torch.load(out / "checkpoints" / "last.state.pt", weights_only=True)
    assert {g["lr_scale"] for g in state["optimizer"]["param_groups"]} == {0.02, 1.0}
    assert sorted({g["initial_lr"] for g in state["optimizer"]["param_groups"]}) == pytest.approx([2e-5, 1e-3])
    best = out / "checkpoints" / "best.safetensors"
    keys = set(load_file(best))
    assert set(build_model(load_model(init).config).state_dict()) | {k for k in keys if k.startswith("cube.")} == keys
    assert "moca3d.cube_config" in read_metadata(best)
    assert not torch.equal(load_model(best).state_dict()["conv1x1.weight"],
                           load_model(init).state_dict()["conv1x1.weight"])      # fine-tuned jointly
    load_cube_model(best)

    metrics = run_eval(eval_config(device="cpu", batch_size=16), p.prepared, tmp_path / "eval", checkpoint=best,
                       features=p.features)
    saved = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert saved[CUBE]["total"]["n"] == saved["total"]["n"] == metrics["total"]["n"] > 0
    for k in ("iou3d", "nhd", "pag_uv_px512"):
        assert np.isfinite(saved[CUBE]["total"][k]), k
    # The box is a cuboid, so none is invalid for the IoU (rectified corners of an untrained net may be).
    assert saved[CUBE]["total"]["iou3d_invalid"] == 0
    assert "MoCA3D-Cube" in (tmp_path / "eval" / "table.txt").read_text()


def test_cube_run_resumes_to_the_same_weights(small_pipeline, tmp_path):
    p = small_pipeline
    init = tiny_moca(tmp_path / "moca.safetensors", p.channels, seed=1)
    straight, split = tmp_path / "straight", tmp_path / "split"
    over = cube_overrides(**{"train.ema_decay": 0.0})   # EMA resume is the train stage's own test
    run_train(load_recipe("moca3d_cube", over), p.prepared, p.features, straight, init=init)
    run_train(load_recipe("moca3d_cube", over), p.prepared, p.features, split, init=init, stop_after=1)
    run_train(resume_recipe(split), p.prepared, p.features, split, resume=True)
    a = load_file(straight / "checkpoints" / "last.safetensors")
    b = load_file(split / "checkpoints" / "last.safetensors")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # A later cube run can start from a cube checkpoint: the adapter comes along.
    again = tmp_path / "again"
    run_train(load_recipe("moca3d_cube", cube_overrides(**{"train.epochs": 1})), p.prepared, p.features, again,
              init=straight / "checkpoints" / "last.safetensors")
    assert (again / "manifest.json").is_file()


def test_cube_recipe_errors(small_pipeline, tmp_path):
    p = small_pipeline
    with pytest.raises(MocaError, match="pass --init"):
        run_train(load_recipe("moca3d_cube", cube_overrides()), p.prepared, p.features, tmp_path / "a")
    assert not (tmp_path / "a").exists()
    with pytest.raises(MocaError, match="aug.rotation_deg 0 and aug.flip_prob 0"):
        load_recipe("moca3d_cube", cube_overrides(**{"aug.enabled": "true", "aug.rotation_deg": 10}))
    with pytest.raises(MocaError, match="roi_erase_min"):
        load_recipe("moca3d_cube", cube_overrides(**{"cube.roi_erase_min": 0.6}))
    # An adapter of another size than the recipe's does not load silently.
    other_size = section("cube", CubeConfig, roi_channels=8, hidden=24)
    init = save_checkpoint(tmp_path / "cube.safetensors", MoCA3DCube(tiny_net(p.channels), other_size))
    with pytest.raises(MocaError, match="cube. keys"):
        run_train(load_recipe("moca3d_cube", cube_overrides()), p.prepared, p.features, tmp_path / "c", init=init)


@pytest.mark.slow
def test_cube_ddp_two_processes_gloo(small_pipeline, tmp_path):
    """`torchrun --nproc-per-node 2 moca3d train --recipe moca3d_cube`: every parameter of the joint
    model gets a gradient (DDP without find_unused_parameters), rank 0 writes."""
    import os
    import subprocess
    import sys

    p = small_pipeline
    init = tiny_moca(tmp_path / "moca.safetensors", p.channels)
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "moca3d_cli.cli", "train", "--prepared", str(p.prepared), "--features", str(p.features),
           "--out", str(out), "--recipe", "moca3d_cube", "--init", str(init), *cube_overrides()]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "accumulation 1 × world 2" in run.stdout.replace("\n", " ")
    assert len(read_results(out / "results.csv")) == 2
    load_cube_model(out / "checkpoints" / "best.safetensors")


@pytest.mark.slow
def test_cube_box_beats_rectified_corners_on_the_test_split(tmp_path):
    # MoCA3D briefly trained on synthetic data, then the adapter on it: the parametric box's IoU3D on
    # the test split is above that of the network's own corners after rectification.
    from fixtures_pipeline import build_pipeline

    p = build_pipeline(tmp_path / "data", images=240, seed=3)
    common = {"train.num_workers": 0, "train.device": "cpu", "train.val_samples": 32, "train.val_batch_size": 32,
              "train.batch_size": 16, "train.effective_batch_size": 32, "train.seed": 0, "train.warmup_epochs": 1,
              "train.epoch_length": 256, "model.dropout": 0.0, "aug.noise_start_epoch": 2}
    moca = {**common, "model.feature_channels": p.channels, "model.d_model": 32, "model.nhead": 2,
            "model.encoder_layers": 1, "model.decoder_layers": 1, "model.dim_feedforward": 64,
            "model.heatmap_size": 64, "train.epochs": 5}
    run_train(load_recipe("demo", [f"{k}={v}" for k, v in moca.items()]), p.prepared, p.features, tmp_path / "moca")
    cube = {**common, "train.epochs": 3, "train.lr": 1e-3, "train.ema_decay": 0.99}
    run_train(load_recipe("moca3d_cube", [f"{k}={v}" for k, v in cube.items()]), p.prepared, p.features,
              tmp_path / "cube", init=tmp_path / "moca" / "checkpoints" / "best.safetensors")
    m = run_eval(eval_config(device="cpu"), p.prepared, tmp_path / "eval",
                 checkpoint=tmp_path / "cube" / "checkpoints" / "best.safetensors", features=p.features)
    assert m[CUBE]["total"]["iou3d"] > m["total"]["iou3d"]
