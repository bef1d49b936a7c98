"""`prepare --box-fill sam2`: the real SAM2 box filler (tiny reference checkpoint) on synth images."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

from moca3d_cli.boxfill.boxes import Sam2BoxFiller
from moca3d_cli.cli import main
from moca3d_cli.config.data import PrepareConfig
from moca3d_cli.data.omni3d import read_omni3d
from moca3d_cli.data.samples import read_samples
from moca3d_cli.data.synth_scenes import SynthConfig, write_synth
from moca3d_cli.recipe_loader import load_sections
from moca3d_cli.stages.prepare import process_file


@pytest.fixture(scope="module")
def setup(reference, tmp_path_factory):
    d = tmp_path_factory.mktemp("sam2prep")
    for name in ("sam2_tiny_original.pt", "sam2_tiny_original.yaml"):
        shutil.copy(reference / "backbones" / name, d / name)
    data = d / "synth"
    write_synth(SynthConfig(images=12, seed=2), data)
    # the file with the fewest images that still has boxes to complete keeps SAM2 time small
    files = []
    for path in sorted((data / "Omni3D").glob("Syn*_*.json")):
        f = read_omni3d(path)
        counts = process_file(f, _cfg(box_fill="none")).counts()
        n_missing = counts["dropped"].get("no_tight_box", 0)
        if n_missing:
            files.append((len(f.images.image_id), path, n_missing))
    _, path, n_missing = min(files)
    return {"ckpt": d / "sam2_tiny_original.pt", "data": data, "file": path, "n_missing": n_missing}


class RecordingFiller(Sam2BoxFiller):
    """The real filler, remembering each call's image size and prompts."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.calls = []

    def boxes_and_scores(self, image_rgb, prompts_px):
        self.calls.append((image_rgb.shape, np.array(prompts_px)))
        return super().boxes_and_scores(image_rgb, prompts_px)


def _cfg(**changes):
    cfg = load_sections("demo", None, {"prepare": PrepareConfig})["prepare"]
    return dataclasses.replace(cfg, **changes)


@pytest.mark.slow
def test_one_call_per_image_with_clamped_prompts(setup):
    filler = RecordingFiller(setup["ckpt"], device="cpu")
    f = read_omni3d(setup["file"])
    r = process_file(f, _cfg(box_fill="sam2"), filler, setup["data"])
    prompts = sum(len(p) for _, p in filler.calls)
    assert 0 < prompts <= setup["n_missing"]
    missing_images = {int(i) for i in f.annotations.image_id[~f.annotations.has_tight]}
    assert len(filler.calls) <= len(missing_images)
    for shape, p in filler.calls:
        H, W = shape[:2]
        assert (p[:, [0, 2]] >= 0).all() and (p[:, [0, 2]] <= W - 1).all()
        assert (p[:, [1, 3]] >= 0).all() and (p[:, [1, 3]] <= H - 1).all()
        assert (p[:, 2] > p[:, 0]).all() and (p[:, 3] > p[:, 1]).all()
    c = r.counts()
    assert set(r.box_source) <= {"annotated", "sam2"}
    assert "no_tight_box" not in c["dropped"]


def test_cli_box_fill_sam2(setup, tmp_path):
    out = tmp_path / "prepared"
    rc = main(["--quiet", "prepare", "--omni3d", str(setup["file"]), "--images-root", str(setup["data"]),
               "--out", str(out), "--recipe", "demo", "--box-fill", "sam2", "--sam2", str(setup["ckpt"]),
               "--device", "cpu"])
    assert rc == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert any(i["role"] == "sam2" for i in manifest["inputs"])
    report = json.loads((out / "report.json").read_text())
    total = report["total"]
    assert total["box_source"]["projected"] == 0 and "no_tight_box" not in total["dropped"]
    # every missing box that reached the box rule was completed by SAM2 or counted as failed
    reached = total["box_source"]["sam2"] + total["dropped"].get("box_fill_failed", 0)
    assert reached <= setup["n_missing"]
    for path in (out / "annotations").glob("*.json"):
        for a in json.loads(path.read_text())["annotations"]:
            assert a["bbox2D_tight_source"] in ("annotated", "sam2")
            if a["bbox2D_tight_source"] == "sam2":
                x1, y1, x2, y2 = a["bbox2D_tight"]
                assert 0 <= x1 <= x2 and 0 <= y1 <= y2


def _escape(root, tmp_path, how):
    """A file_path for `how` that leaves `root`, pointing at a real image (so only the path is wrong)."""
    outside = tmp_path / "outside.jpg"
    if how == "dotdot":
        return "../outside.jpg"
    if how == "absolute":
        return str(outside)
    link = root / "escape.jpg"
    link.symlink_to(outside)
    return link.name


@pytest.mark.parametrize("how", ["dotdot", "absolute", "symlink"])
def test_file_path_outside_images_root_is_a_counted_drop(setup, tmp_path, capsys, how):
    # a copy of the synth data as the root, and a JSON whose image that SAM2 would read leaves it: its
    # annotations are dropped as image_outside_root before SAM2 runs, and the artifact never lists the path
    root = tmp_path / "root"
    shutil.copytree(setup["data"], root)
    data = json.loads(setup["file"].read_text())
    f = read_omni3d(setup["file"])
    needs_fill = int(f.annotations.image_id[~f.annotations.has_tight][0])
    image = next(im for im in data["images"] if im["id"] == needs_fill)
    shutil.copy(root / image["file_path"], tmp_path / "outside.jpg")
    image["file_path"] = _escape(root, tmp_path, how)
    src = tmp_path / setup["file"].name
    src.write_text(json.dumps(data))
    out = tmp_path / "prepared"
    # a symlink out is an escape only with prepare.confine_symlinks (by default prepare follows symlinks)
    rc = main(["--quiet", "prepare", "--omni3d", str(src), "--images-root", str(root), "--out", str(out),
               "--recipe", "demo", "--box-fill", "sam2", "--sam2", str(setup["ckpt"]), "--device", "cpu",
               f"prepare.confine_symlinks={str(how == 'symlink').lower()}"])
    assert rc == 0, capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    on_image = sum(a["image_id"] == needs_fill for a in data["annotations"])
    assert report["total"]["dropped"]["image_outside_root"] == on_image
    assert image["file_path"] not in list(read_samples(out).file_path)
