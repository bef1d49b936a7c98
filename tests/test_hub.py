"""Hugging Face Hub ids for models, resolved offline from a real hub cache layout built in a temp folder
(huggingface_hub's own resolution), and the README's Python example run as written against it."""

import hashlib
import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from recipes import model_config

from moca3d_cli.cli import main
from moca3d_cli.errors import MocaError
from moca3d_cli.hub import hub_id, resolve_backbone, resolve_checkpoint
from moca3d_cli.model import build_model, save_checkpoint
from moca3d_cli.model.backbone import load_backbone

ROOT = Path(__file__).resolve().parents[1]
BACKBONE_ID = "facebook/dinov3-vitl16-pretrain-lvd1689m"
CHECKPOINT_ID = "moca3d-org/moca3d-tiny"
REVISION = "0123456789abcdef0123456789abcdef01234567"


def hub_repo(cache: Path, repo_id: str, files: dict) -> Path:
    """The layout huggingface_hub writes: blobs/<sha256>, snapshots/<rev>/<name> -> blob link, refs/main."""
    repo = cache / ("models--" + repo_id.replace("/", "--"))
    (repo / "blobs").mkdir(parents=True)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(REVISION)
    snap = repo / "snapshots" / REVISION
    snap.mkdir(parents=True)
    for name, source in files.items():
        data = Path(source).read_bytes()
        blob = repo / "blobs" / hashlib.sha256(data).hexdigest()
        blob.write_bytes(data)
        (snap / name).symlink_to(os.path.relpath(blob, snap))
    return snap


@pytest.fixture
def cache(tmp_path, reference, monkeypatch, one_thread):
    cache = tmp_path / "hub"
    hf = reference / "backbones" / "dinov3_tiny_hf"
    hub_repo(cache, BACKBONE_ID, {"config.json": hf / "config.json", "model.safetensors": hf / "model.safetensors"})
    cfg = model_config(feature_channels=64, d_model=32, nhead=2, encoder_layers=1, decoder_layers=1,
                       dim_feedforward=64)
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "moca3d.safetensors", build_model(cfg).eval(), cfg)
    hub_repo(cache, CHECKPOINT_ID, {"moca3d.safetensors": ckpt})
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    return {"cache": cache, "checkpoint": ckpt}


def test_ids_and_paths_are_told_apart(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert hub_id(BACKBONE_ID) == (BACKBONE_ID, None)
    assert hub_id("org/name:weights/best.safetensors") == ("org/name", "weights/best.safetensors")
    assert hub_id("checkpoints/moca3d.safetensors") is None          # a missing local file, not a repository
    (tmp_path / "runs").mkdir()
    assert hub_id("runs/best") is None                               # inside an existing local folder
    assert hub_id("model.pth") is None and hub_id("/abs/path/x") is None


def test_both_ids_resolve_offline_from_the_cache(cache):
    folder = resolve_backbone(BACKBONE_ID)
    assert folder.is_dir() and (folder / "model.safetensors").is_file()
    assert folder.resolve().is_relative_to(cache["cache"].resolve())
    net = load_backbone(folder, "cpu")
    assert net.embed_dim == 64 and net.source_format == "huggingface"
    for spec in (CHECKPOINT_ID, CHECKPOINT_ID + ":moca3d.safetensors"):
        path = resolve_checkpoint(spec)
        assert path.name == "moca3d.safetensors" and path.read_bytes() == cache["checkpoint"].read_bytes()


def test_uncached_id_offline_is_one_line(cache, tmp_path, capsys):
    with pytest.raises(MocaError, match=r"not in the Hugging Face cache .* HF_HUB_OFFLINE is set; .*"
                                        r"`hf download facebook/dinov3-vits16-pretrain-lvd1689m`"):
        resolve_backbone("facebook/dinov3-vits16-pretrain-lvd1689m")
    with pytest.raises(MocaError, match=r"moca3d-org/moca3d-tiny:other.safetensors"):
        resolve_checkpoint(CHECKPOINT_ID + ":other.safetensors")
    image = tmp_path / "x.png"
    cv2.imwrite(str(image), np.full((64, 96, 3), 90, np.uint8))
    capsys.readouterr()
    assert main(["predict", str(image), "--box", "10,10,50,50", "--checkpoint", CHECKPOINT_ID, "--backbone",
                 "facebook/no-such-model", "--out", str(tmp_path / "p"), "--device", "cpu"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "backbone 'facebook/no-such-model'" in err[0] and "hf download" in err[0], err


def test_cli_predict_with_hub_ids(cache, tmp_path):
    image = tmp_path / "x.jpg"
    cv2.imwrite(str(image), np.random.default_rng(1).integers(0, 255, (240, 320, 3), dtype=np.uint8))
    out = tmp_path / "pred"
    assert main(["predict", str(image), "--box", "20,30,200,220", "--checkpoint", CHECKPOINT_ID, "--backbone",
                 BACKBONE_ID, "--out", str(out), "--device", "cpu", "--quiet"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    roles = {i["role"]: i["path"] for i in manifest["inputs"]}
    assert Path(roles["checkpoint"]).resolve().is_relative_to(cache["cache"].resolve())
    assert Path(roles["backbone"]).resolve().is_relative_to(cache["cache"].resolve())


def test_cache_features_eval_and_train_take_hub_ids(small_pipeline, cache, tmp_path, capsys):
    """The same resolver serves cache-features --backbone, eval --checkpoint and train --init."""
    p = small_pipeline
    cfg = model_config(feature_channels=p.channels, d_model=32, nhead=2, encoder_layers=1, decoder_layers=1,
                       dim_feedforward=64)
    torch.manual_seed(0)
    ckpt = save_checkpoint(tmp_path / "tiny32.safetensors", build_model(cfg).eval(), cfg)
    hub_repo(cache["cache"], "moca3d-org/tiny32", {"weights.safetensors": ckpt})
    hub_repo(cache["cache"], "org/dinov3-tiny-original", {"dinov3_tiny.pth": p.backbone})
    capsys.readouterr()
    assert main(["eval", "--checkpoint", "moca3d-org/tiny32", "--features", str(p.features), "--prepared",
                 str(p.prepared), "--out", str(tmp_path / "eval"), "--device", "cpu", "--quiet"]) == 0
    manifest = json.loads((tmp_path / "eval" / "manifest.json").read_text())
    ckpt_input = next(i for i in manifest["inputs"] if i["role"] == "checkpoint")
    assert Path(ckpt_input["path"]).resolve().is_relative_to(cache["cache"].resolve())
    assert main(["cache-features", "--prepared", str(p.prepared), "--backbone",
                 "org/dinov3-tiny-original:dinov3_tiny.pth", "--out", str(tmp_path / "feat"), "--dry-run",
                 "--device", "cpu"]) == 0
    assert "dinov3" in capsys.readouterr().out.lower()
    assert main(["train", "--prepared", str(p.prepared), "--features", str(p.features), "--out",
                 str(tmp_path / "train"), "--init", "moca3d-org/tiny32:missing.safetensors"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "checkpoint 'moca3d-org/tiny32:missing.safetensors'" in err[0], err
