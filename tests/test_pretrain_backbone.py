"""The demo's pretrained backbone: the shipped file, its dense targets, its export and its reproduction command."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from moca3d_cli.cli import main
from moca3d_cli.errors import MocaError
from moca3d_cli.geometry import letterbox
from moca3d_cli.geometry.surface_maps import LOG_DEPTH_CENTRE, OFFSET_SCALE_PX, channel_slices, scene_targets
from moca3d_cli.model.backbone import load_backbone
from moca3d_cli.stages.pretrain_backbone import (
    SHIPPED_REPORT,
    SHIPPED_WEIGHTS,
    load_config,
    sha256_file,
    shipped_backbone,
)

# The shipped file's checksum, written here by hand: a changed file must change this line too.
SHIPPED_SHA256 = "91349e790c6e41f15359943d24ed0c913ba265509f610d6ded4583d5235668b2"


def test_the_shipped_backbone_is_the_recorded_file_and_loads_through_the_dinov3_loader(tmp_path):
    assert sha256_file(SHIPPED_WEIGHTS) == SHIPPED_SHA256 == json.loads(SHIPPED_REPORT.read_text())["sha256"]
    assert SHIPPED_WEIGHTS.stat().st_size <= 2 * 1024 * 1024
    path, info = shipped_backbone()
    assert "not DINOv3" in info["what"] and info["command"].startswith("moca3d pretrain-backbone")
    assert info["config"]["seed"] >= 1000 and info["read_back_max_rel_error"] < 0.02
    # A copy, as the demo loads it: the loader caches a checksum beside the file, never in the package.
    copy = tmp_path / "dinov3_vit_tiny.pth"
    shutil.copyfile(path, copy)
    backbone = load_backbone(copy, device="cpu")
    assert backbone.source_format == "original" and backbone.checkpoint_sha256 == SHIPPED_SHA256
    assert (backbone.embed_dim, backbone.patch_size) == (info["config"]["embed_dim"], info["config"]["patch_size"])
    feats = backbone.features(torch.zeros(1, 3, 128, 128))
    assert feats.shape == (1, backbone.embed_dim, 128 // backbone.patch_size, 128 // backbone.patch_size)
    assert torch.isfinite(feats).all()


def test_a_changed_shipped_file_is_refused(tmp_path, monkeypatch):
    import moca3d_cli.stages.pretrain_backbone as pb

    copy = tmp_path / "demo_backbone.pth"
    data = bytearray(SHIPPED_WEIGHTS.read_bytes())
    data[len(data) // 2] ^= 0xFF
    copy.write_bytes(bytes(data))
    (tmp_path / "demo_backbone.json").write_text(SHIPPED_REPORT.read_text())
    monkeypatch.setattr(pb, "SHIPPED_WEIGHTS", copy)
    monkeypatch.setattr(pb, "SHIPPED_REPORT", tmp_path / "demo_backbone.json")
    with pytest.raises(MocaError, match="demo_backbone.pth: sha256"):
        pb.shipped_backbone()


def test_export_to_the_original_layout_reproduces_the_trained_features(tmp_path):
    from moca3d_cli.model.pretrain import PretrainNet, to_original_state_dict, vit_config

    torch.manual_seed(0)
    net = PretrainNet(vit_config(32, 2, 2, 16, num_register_tokens=2), 5, 2).eval()
    with torch.no_grad():     # make every tensor count: layerscale and biases away from their init
        for p in net.vit.parameters():
            p.add_(0.05 * torch.randn_like(p))
    torch.save(to_original_state_dict(net.vit), tmp_path / "vit.pth")
    backbone = load_backbone(tmp_path / "vit.pth", device="cpu")
    x = torch.randn(2, 3, 64, 96)
    with torch.no_grad():
        assert torch.allclose(backbone.features(x), net.features(x), atol=1e-5)


def _cube_scene():
    """One 2 m cube 10 m ahead, turned 30° about the vertical, in a 640x480 camera with f = 500."""
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    unit = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                     [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], dtype=float)
    return unit @ R.T + np.array([0.0, 0.0, 10.0]), K


def test_scene_targets_mark_the_object_its_corners_and_their_depths():
    corners, K = _cube_scene()
    lb = letterbox(640, 480, 512)
    cells = 64
    t = scene_targets([corners], [10.0], K, lb, cells)
    sl = channel_slices()
    uv = corners @ K.T
    uv_lb = lb.to_letterbox_px(uv[:, :2] / uv[:, 2:])
    cell = lb.size / cells
    fg = t[sl["fg"]][0] > 0
    # The object covers the cells around its projected centre and none outside its 2D box.
    u0, v0 = lb.to_letterbox_px(np.array([320.0, 240.0]))
    assert fg[int(v0 // cell), int(u0 // cell)]
    ys, xs = np.nonzero(fg)
    assert xs.min() * cell >= uv_lb[:, 0].min() - cell and (xs.max() + 1) * cell <= uv_lb[:, 0].max() + cell
    # Every covered cell points to the same 8 corners (canonical order: bottom by u, then top by u).
    i, j = ys[0], xs[0]
    centre = np.array([(j + 0.5) * cell, (i + 0.5) * cell])
    pointed = t[sl["offsets"], i, j].reshape(8, 2) * OFFSET_SCALE_PX + centre
    assert sorted(map(tuple, np.round(pointed, 1))) == sorted(map(tuple, np.round(uv_lb, 1)))
    assert np.all(np.diff(pointed[:4, 0]) >= 0) and pointed[:4, 1].min() >= pointed[4:, 1].max() - 1e-6
    depth_virtual = corners[:, 2] * 480 / 500.0
    assert np.allclose(np.sort(t[sl["depths"], i, j]), np.sort(np.log(depth_virtual) - LOG_DEPTH_CENTRE), atol=1e-3)
    # Normals are unit vectors facing the camera; the heatmaps peak near the corners.
    normal = t[sl["normal"], i, j]
    assert abs(np.linalg.norm(normal) - 1) < 1e-4
    for k, (u, v) in enumerate(pointed):
        peak = np.unravel_index(np.argmax(t[sl["heat"]][k]), (cells, cells))
        assert abs((peak[1] + 0.5) * cell - u) <= cell and abs((peak[0] + 0.5) * cell - v) <= cell
    assert not t[sl["offsets"]][:, ~fg].any()


def test_an_object_behind_a_nearer_one_owns_only_what_shows():
    corners, K = _cube_scene()
    near = (corners - [0, 0, 10.0]) * 0.5 + [0, 0, 6.0]
    lb = letterbox(640, 480, 512)
    both = scene_targets([corners, near], [10.0, 6.0], K, lb, 64)
    alone = scene_targets([corners], [10.0], K, lb, 64)
    sl = channel_slices()
    covered = both[sl["fg"]][0] > 0
    assert covered.sum() >= (alone[sl["fg"]][0] > 0).sum()
    assert not np.allclose(both[sl["depths"]], alone[sl["depths"]])


def test_pretrain_seeds_below_1000_are_refused():
    with pytest.raises(MocaError, match="seed 7 must be >= 1000"):
        load_config(overrides=["pretrain.seed=7"])


def test_quick_reproduction_command_writes_a_loadable_backbone(tmp_path, one_thread):
    out = tmp_path / "pt"
    assert main(["pretrain-backbone", "--quick", "--out", str(out), "--quiet"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["sha256"] == sha256_file(out / "backbone.pth")
    assert report["command"] == f"moca3d pretrain-backbone --out {out} --quick"
    assert report["read_back_max_rel_error"] < 0.02 and len(report["history"]) == 1
    backbone = load_backbone(out / "backbone.pth", device="cpu")
    assert backbone.embed_dim == report["config"]["embed_dim"]
