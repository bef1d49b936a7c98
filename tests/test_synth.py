"""`moca3d synth`: Omni3D layout, every field filled consistently, deterministic, and prepare-able."""

import hashlib
import json

import cv2
import numpy as np
import pytest
from recipes import letterbox_px

from moca3d_cli.cli import main
from moca3d_cli.config.data import PrepareConfig
from moca3d_cli.data.samples import read_samples
from moca3d_cli.data.synth_scenes import SOURCES, SynthConfig, cuboid_corners, write_synth
from moca3d_cli.geometry import canonical_order, letterbox, project
from moca3d_cli.recipe_loader import load_sections
from moca3d_cli.stages.prepare import run_prepare

LETTERBOX_PX = letterbox_px("demo")


@pytest.fixture(scope="module")
def synth_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "data"
    write_synth(SynthConfig(images=40, seed=5), out)
    return out


def _files(root):
    return {p.name: json.loads(p.read_text()) for p in sorted((root / "Omni3D").glob("*_*.json"))}


def test_layout_and_fields(synth_dir):
    files = _files(synth_dir)
    assert (synth_dir / "Omni3D" / "stats.json").is_file()
    assert {n.rsplit("_", 1)[1] for n in files} == {"train.json", "val.json", "test.json"}
    assert {n.rsplit("_", 1)[0] for n in files} <= {s.name for s in SOURCES}
    n_ann = 0
    for name, data in files.items():
        assert data["info"]["name"] + "_" + data["info"]["split"] + ".json" == name
        assert {c["name"] for c in data["categories"]} >= {"car", "chair", "cup"}
        images = {im["id"]: im for im in data["images"]}
        for im in data["images"]:
            img = cv2.imread(str(synth_dir / im["file_path"]))
            assert img.shape[:2] == (im["height"], im["width"])
            assert 518 * 0.97 <= im["K"][0][0] <= 1708 * 1.03
        for a in data["annotations"]:
            n_ann += 1
            im = images[a["image_id"]]
            corners = np.asarray(a["bbox3D_cam"])
            np.testing.assert_allclose(corners, cuboid_corners(a["center_cam"], a["dimensions"], a["R_cam"]))
            R = np.asarray(a["R_cam"])
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
            w, h, length = a["dimensions"]
            # Omni3D vertex order: v0 = (-l/2, -h/2, -w/2) and v6 = (+l/2, +h/2, +w/2) in the object frame
            np.testing.assert_allclose(R.T @ (corners[0] - a["center_cam"]), [-length / 2, -h / 2, -w / 2],
                                       atol=1e-9)
            np.testing.assert_allclose(R.T @ (corners[6] - a["center_cam"]), [length / 2, h / 2, w / 2], atol=1e-9)
            assert a["behind_camera"] == (a["center_cam"][2] < 0)
            tight, proj = a["bbox2D_tight"], a["bbox2D_proj"]
            if tight[0] >= 0:
                assert proj[0] - 1 <= tight[0] < tight[2] <= proj[2] + 1
                assert 0 <= tight[0] and tight[2] <= im["width"] and tight[3] <= im["height"]
                assert 0 < a["visibility"] <= 1 and 0 <= a["truncation"] <= 1
            if name.startswith("SynKITTI"):
                assert a["lidar_pts"] >= 0 and a["segmentation_pts"] == -1 and a["depth_error"] == -1
            if name.startswith("SynSUNRGBD"):
                assert a["lidar_pts"] == -1 and a["segmentation_pts"] >= 0 and a["depth_error"] >= 0
    assert n_ann > 60


def test_deterministic(tmp_path):
    first, again = tmp_path / "first", tmp_path / "again"
    write_synth(SynthConfig(images=10, seed=5), first)
    write_synth(SynthConfig(images=10, seed=5), again)

    def digest(root):
        return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file()}

    assert digest(again) == digest(first)
    other = tmp_path / "other"
    write_synth(SynthConfig(images=10, seed=6), other)
    assert digest(other) != digest(first)


def test_round_trip_through_prepare(synth_dir, tmp_path):
    cfg = load_sections("demo", None, {"prepare": PrepareConfig})["prepare"]
    result = run_prepare(cfg, [synth_dir / "Omni3D"], synth_dir, tmp_path / "prepared", letterbox_px=LETTERBOX_PX)
    s = read_samples(tmp_path / "prepared")
    total = result.report["total"]
    assert len(s) == total["kept"] > 30
    assert set(s.split) == {"train", "val", "test"}
    assert len(set(s.dataset)) >= 3
    # filters had something to drop, and the missing tight boxes were completed from the corners
    assert total["dropped"].get("corner_z_le_0", 0) + total["dropped"].get("quality_poor", 0) > 0
    assert total["box_source"]["projected"] > 0
    assert (s.box_source == "projected").sum() == total["box_source"]["projected"]
    assert (s.corners_norm >= 0).all() and (s.corners_norm <= 1).all()
    # letterboxed corners go back to the projection of bbox3D_cam in canonical order
    for i in range(0, len(s), 7):
        w, h = s.width[s.image_index[i]], s.height[s.image_index[i]]
        uv = letterbox(w, h, s.letterbox_px).from_norm(s.corners_norm[i])
        expected = project(s.bbox3d_cam[i].astype(np.float64), s.K[i].astype(np.float64))
        np.testing.assert_array_equal(canonical_order(expected), s.corner_order[i])
        np.testing.assert_allclose(uv, expected[s.corner_order[i]], atol=2e-2)
        assert (synth_dir / s.file_path[s.image_index[i]]).is_file()


def test_cli_synth(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["--quiet", "synth", str(out), "--images", "3", "--seed", "1"]) == 0
    assert list((out / "Omni3D").glob("*.json"))
    assert main(["--quiet", "synth", str(out), "--images", "3"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "already exists" in err[0]
    assert main(["--quiet", "synth", str(out), "--images", "2", "--overwrite"]) == 0
    assert sum(len(json.loads(p.read_text())["images"]) for p in (out / "Omni3D").glob("*_*.json")) == 2
