"""`moca3d train` end to end on a small real prepared + features pair (synth -> prepare -> cache-features)."""

import json
import shutil

import h5py
import numpy as np
import pytest
import torch
from recipes import section
from safetensors.torch import load_file

from moca3d_cli.artifacts import read_manifest
from moca3d_cli.cli import main
from moca3d_cli.config.train import AugConfig
from moca3d_cli.data.augment import FeatureAugment, apply_batch
from moca3d_cli.data.dataset import EpochSampler, FeatureSamples
from moca3d_cli.data.features import FeatureReader
from moca3d_cli.data.samples import read_samples
from moca3d_cli.errors import MocaError
from moca3d_cli.model import load_model, read_metadata
from moca3d_cli.stages.train import load_recipe, read_results, resume_recipe, run_train


def tiny_overrides(channels, **train):
    # A network small enough for a few CPU steps a second: one layer each way, a 64×64 heatmap.
    # Token masking and box-prior dropout stay on, so resuming must restore the RNG to match.
    over = {"model.feature_channels": channels, "model.d_model": 16, "model.nhead": 1, "model.encoder_layers": 1,
            "model.decoder_layers": 1, "model.dim_feedforward": 32, "model.dropout": 0.0, "model.heatmap_size": 64,
            "train.epochs": 4, "train.epoch_length": 16, "train.batch_size": 4, "train.effective_batch_size": 8,
            "train.warmup_epochs": 1, "train.lr": 1e-3, "train.num_workers": 0, "train.val_samples": 8,
            "train.val_batch_size": 8,
            "train.ema_decay": 0.9, "train.seed": 0, "train.device": "cpu", "aug.noise_start_epoch": 2}
    over.update({f"train.{k}": v for k, v in train.items()})
    return [f"{k}={v}" for k, v in over.items()]


def tiny_recipe(channels, **train):
    # On the paper's recipe, whose values stay put while the demo recipe is tuned for the CPU.
    return load_recipe("omni3d_paper", tiny_overrides(channels, **train))


def test_run_directory(small_pipeline, tmp_path):
    p = small_pipeline
    out = tmp_path / "run"
    run_train(tiny_recipe(p.channels, epochs=2), p.prepared, p.features, out)
    for name in ("config.yaml", "results.csv", "checkpoints/last.safetensors", "checkpoints/last.state.pt",
                 "checkpoints/best.safetensors", "plots/loss.png", "plots/val.png", "plots/lr.png"):
        assert (out / name).is_file(), name
    rows = read_results(out / "results.csv")
    assert [r["epoch"] for r in rows] == ["0", "1"]
    for col in ("lr", "loss", "loss_coarse", "loss_fine", "loss_depths", "val_pag_uv_px512_ema",
                "val_pag_d_pct_ema", "val_pag_uv_px512_online", "val_pag_d_pct_online", "seconds"):
        assert col in rows[0] and np.isfinite(float(rows[0][col])), col
    manifest = read_manifest(out, "train")
    roles = {i["role"]: i for i in manifest["inputs"]}
    assert roles["prepared"]["id"] == read_manifest(p.prepared)["id"]
    assert roles["features"]["id"] == read_manifest(p.features)["id"]
    assert manifest["params"]["train"]["epochs"] == 2
    assert manifest["stats"]["best"]["weights"] in ("ema", "online")
    # Resolved config reloads as the same recipe; checkpoints load through the model's loader.
    assert resume_recipe(out) == tiny_recipe(p.channels, epochs=2)
    best = load_model(out / "checkpoints" / "best.safetensors")
    assert best.config.d_model == 16
    assert read_metadata(out / "checkpoints" / "best.safetensors")["weights"] == manifest["stats"]["best"]["weights"]
    assert "conv1x1.weight" in load_file(out / "checkpoints" / "last.safetensors")
    # TensorBoard got the same numbers, one step per epoch (read back by TensorBoard's own reader).
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(out / "tensorboard"))
    events.Reload()
    logged = events.Tags()["scalars"]
    for col in ("lr", "loss", "val_pag_uv_px512_ema", "val_pag_uv_px512_online", "seconds"):
        assert col in logged, col
        points = events.Scalars(col)
        assert [e.step for e in points] == [0, 1], col
        assert [e.value for e in points] == pytest.approx([float(r[col]) for r in rows], rel=1e-6), col
    # The LR after warm-up epoch 1 (2 optimizer steps per epoch) is at its peak, stepped per optimizer step.
    assert float(rows[0]["lr"]) == pytest.approx(1e-3 * 1.0)
    # A finished run does not resume without more epochs; an existing folder is not overwritten.
    with pytest.raises(MocaError, match="all 2 epochs are done"):
        run_train(resume_recipe(out), p.prepared, p.features, out, resume=True)
    read_manifest(out, "train")                               # the refused resume left the run as it was
    with pytest.raises(MocaError, match="already exists; pass --resume"):
        run_train(tiny_recipe(p.channels), p.prepared, p.features, out)


def test_resume_gives_identical_weights_and_losses(small_pipeline, tmp_path):
    p = small_pipeline
    straight, split = tmp_path / "straight", tmp_path / "split"
    run_train(tiny_recipe(p.channels), p.prepared, p.features, straight)
    run_train(tiny_recipe(p.channels), p.prepared, p.features, split, stop_after=2)
    assert not (split / "manifest.json").exists()            # incomplete until the schedule ends
    assert len(read_results(split / "results.csv")) == 2
    run_train(resume_recipe(split), p.prepared, p.features, split, resume=True)
    a = load_file(straight / "checkpoints" / "last.safetensors")
    b = load_file(split / "checkpoints" / "last.safetensors")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    ra, rb = read_results(straight / "results.csv"), read_results(split / "results.csv")
    loss_cols = [k for k in ra[0] if k.startswith(("loss", "val_", "lr", "weight"))]
    assert [[r[k] for k in loss_cols] for r in ra] == [[r[k] for k in loss_cols] for r in rb]
    sa = torch.load(straight / "checkpoints" / "last.state.pt", weights_only=True)
    sb = torch.load(split / "checkpoints" / "last.state.pt", weights_only=True)
    assert all(torch.equal(sa["ema"][k], sb["ema"][k]) for k in sa["ema"])
    read_manifest(split, "train")


def test_a_resume_with_more_epochs_follows_the_new_cosine(small_pipeline, tmp_path):
    # The LR schedule is restored with the resume state; its length must be the resumed recipe's, not the first
    # run's (which, past its end, trained at LR 0).
    p = small_pipeline
    out = tmp_path / "run"
    run_train(tiny_recipe(p.channels, epochs=2), p.prepared, p.features, out)
    run_train(resume_recipe(out, ["train.epochs=4"]), p.prepared, p.features, out, resume=True)
    lrs = [float(r["lr"]) for r in read_results(out / "results.csv")]
    assert len(lrs) == 4 and lrs[1] == 0.0 and lrs[2] > 0.0      # the old end, then the new cosine
    state = torch.load(out / "checkpoints" / "last.state.pt", weights_only=True)
    assert state["scheduler"]["lr_lambdas"][0]["epochs"] == 4


def test_noise_and_jitter_reach_persistent_workers(small_pipeline):
    """From `noise_start_epoch` on, items made in DataLoader workers carry noise; before, they do not."""
    p = small_pipeline
    samples = read_samples(p.prepared, "train")
    reader = FeatureReader(p.features)
    aug = FeatureAugment(section("aug", AugConfig, flip_prob=0.0, rotation_deg=0.0, noise_start_epoch=1))
    sampler = EpochSampler(samples.dataset, samples.image_index, 8, seed=0)
    loader = torch.utils.data.DataLoader(FeatureSamples(samples, reader, aug), batch_size=8, sampler=sampler,
                                         num_workers=2, persistent_workers=True)
    clean = FeatureSamples(samples, reader)
    for epoch, noisy in ((0, False), (1, True), (2, True)):
        sampler.set_epoch(epoch)
        batch = apply_batch(next(iter(loader)))          # noise is drawn in the batched half
        ref = torch.stack([clean[int(r)]["features"] for r in batch["row"]])
        box = torch.stack([clean[int(r)]["box_norm"] for r in batch["row"]])
        diff = (batch["features"] - ref).std().item()
        assert (0.005 < diff < 0.02) if noisy else diff == 0.0, (epoch, diff)
        assert torch.equal(batch["box_norm"], box) != noisy


def test_item_alignment_and_padding_mask(small_pipeline):
    p = small_pipeline
    samples = read_samples(p.prepared, "train")
    ds = FeatureSamples(samples, FeatureReader(p.features))
    item = ds[0]
    assert item["features"].dtype == torch.float32 and item["features"].shape == (p.channels, 32, 32)
    assert item["padding_mask"].shape == (512, 512) and item["padding_mask"].dtype == torch.bool
    # The letterboxed image area is exactly the non-padding area.
    w, h = samples.width[samples.image_index[0]], samples.height[samples.image_index[0]]
    scale = 512 / max(w, h)
    assert int((~item["padding_mask"]).sum()) == round(w * scale) * round(h * scale)
    assert torch.allclose(item["depth_virtual"] / item["virtual_per_m"], item["depth_m"], rtol=1e-4)


def test_nan_loss_stops_with_batch_ids_and_last_checkpoint(small_pipeline, tmp_path):
    p = small_pipeline
    features = tmp_path / "features"
    shutil.copytree(p.features, features)
    out = tmp_path / "run"
    run_train(tiny_recipe(p.channels), p.prepared, features, out, stop_after=1)
    with h5py.File(features / "features.h5", "r+") as f:
        f["features"][...] = np.full(f["features"].shape, np.nan, dtype=np.float16)
    # Epoch 2 starts at optimizer step 2 (2 steps of 8 samples per epoch of 16).
    with pytest.raises(MocaError, match=r"non-finite loss .* epoch 2, optimizer step 2, micro-batch 0; "
                                        r"batch ann_id \[\d+.*last good checkpoint: .*last.safetensors \(epoch 1\)"):
        run_train(resume_recipe(out), p.prepared, features, out, resume=True)


def test_init_from_checkpoint_and_cli(small_pipeline, tmp_path, capsys):
    p = small_pipeline
    first = tmp_path / "first"
    run_train(tiny_recipe(p.channels, epochs=1), p.prepared, p.features, first)
    ckpt = first / "checkpoints" / "last.safetensors"
    out = tmp_path / "tuned"
    args = ["train", "--prepared", str(p.prepared), "--features", str(p.features), "--out", str(out),
            "--recipe", "omni3d_paper", "--init", str(ckpt), *tiny_overrides(p.channels, epochs=1)]
    assert main(args + ["--quiet"]) == 0
    assert any(i["role"] == "init" for i in read_manifest(out, "train")["inputs"])
    # A checkpoint of another model size is refused in one line.
    bad = ["train", "--prepared", str(p.prepared), "--features", str(p.features), "--out", str(tmp_path / "bad"),
           "--recipe", "omni3d_paper", "--init", str(ckpt), *tiny_overrides(p.channels, epochs=1), "model.d_model=32"]
    capsys.readouterr()
    assert main(bad) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: --init") and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "bad").exists()


@pytest.mark.parametrize("override, message", [
    ("train.effective_batch_size=10", "effective_batch_size 10 is not a multiple of train.batch_size"),
    ("train.datasets=[Nowhere]", "train.datasets names 'Nowhere'"),
    ("train.val_split=nosuch", "no samples in split 'nosuch'"),
    ("model.feature_channels=48", "features have 32 channels"),
    ("train.lr=-1", "train.lr must be > 0, got -1"),
    ("train.epochs=0", "train.epochs must be ≥ 1, got 0"),
    ("train.effective_batch_size=0", "train.effective_batch_size must be ≥ 1, got 0"),
    ("train.val_samples=0", "train.val_samples must be ≥ 1, got 0"),
    ("train.ema_decay=5", "train.ema_decay must be in [0, 1), got 5"),
])
def test_bad_settings_are_one_line_errors(small_pipeline, tmp_path, capsys, override, message):
    p = small_pipeline
    out = tmp_path / "run"
    args = ["train", "--prepared", str(p.prepared), "--features", str(p.features), "--out", str(out),
            "--recipe", "omni3d_paper", *tiny_overrides(p.channels), override]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()                                   # refused before anything was written


def test_features_of_another_prepared_artifact_refused(small_pipeline, tmp_path):
    p = small_pipeline
    other = tmp_path / "prepared"
    shutil.copytree(p.prepared, other)
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["id"] = "0" * 64
    (other / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(MocaError, match="made from another prepared artifact"):
        run_train(tiny_recipe(p.channels), other, p.features, tmp_path / "run")


def test_ddp_two_processes_gloo(small_pipeline, tmp_path):
    """`torchrun --nproc-per-node 2 moca3d train` on the CPU: gloo, sharded epochs, rank 0 writes."""
    import os
    import subprocess
    import sys

    p = small_pipeline
    out = tmp_path / "ddp"
    # Effective batch 8 = batch 4 × accumulation 1 × 2 processes.
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "moca3d_cli.cli", "train", "--prepared", str(p.prepared), "--features", str(p.features),
           "--out", str(out), "--recipe", "omni3d_paper", *tiny_overrides(p.channels, epochs=2)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert "accumulation 1 × world 2" in run.stdout.replace("\n", " ")
    assert run.stdout.count("epoch 1/2: loss") == 1 and run.stdout.count("epoch 2/2: loss") == 1   # rank 0 only
    rows = read_results(out / "results.csv")
    assert len(rows) == 2 and all(np.isfinite(float(r["loss"])) for r in rows)
    manifest = read_manifest(out, "train")
    assert manifest["stats"]["epochs"] == 2
    assert sorted(q.name for q in (out / "checkpoints").iterdir()) == ["best.safetensors", "last.safetensors",
                                                                        "last.state.pt"]
    state = torch.load(out / "checkpoints" / "last.state.pt", weights_only=True)
    assert state["world_size"] == 2 and len(state["rng"]) == 2
    load_model(out / "checkpoints" / "best.safetensors")
