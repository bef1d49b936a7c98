"""`moca3d prepare` against the reference preprocessing case, the quality cases, and its own contract."""

import dataclasses
import functools
import json
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest
from image_files import touch_images
from recipes import letterbox_px

from moca3d_cli.cli import main
from moca3d_cli.config.data import QUALITIES, PrepareConfig
from moca3d_cli.data.filters import quality_index
from moca3d_cli.data.omni3d import read_omni3d
from moca3d_cli.data.samples import read_samples
from moca3d_cli.recipe_loader import load_sections
from moca3d_cli.stages.prepare import process_file, run_prepare

LETTERBOX_PX = letterbox_px("omni3d_paper_3src")
prepare_case = functools.partial(run_prepare, letterbox_px=LETTERBOX_PX)


def paper_config(**changes) -> PrepareConfig:
    # the paper's rules without SAM2 completion (omni3d_paper_3src), which these cases do not need
    cfg = load_sections("omni3d_paper_3src", None, {"prepare": PrepareConfig})["prepare"]
    return dataclasses.replace(cfg, **changes)


@pytest.fixture(scope="module")
def case(reference, tmp_path_factory):
    d = reference / "prepare_case_seed1"
    # a copy, so the input fingerprint's sha256 sidecar stays out of the reference folder
    src = tmp_path_factory.mktemp("case") / "input.json"
    shutil.copy(d / "input.json", src)
    touch_images(src, src.parent)
    return {
        "input": src,
        "expected_prepared": d / "expected_prepared.json",
        "kept_ids": json.loads((d / "expected_kept_ids.json").read_text()),
        "prepared": {a["id"]: a for a in json.loads((d / "expected_prepared.json").read_text())["annotations"]},
        "targets": {t["id"]: t for t in json.loads((d / "expected_targets.json").read_text())["targets"]},
    }


@pytest.fixture(scope="module")
def prepared(case, tmp_path_factory):
    out = tmp_path_factory.mktemp("prep") / "prepared"
    result = prepare_case(paper_config(), [case["input"]], case["input"].parent, out)
    return out, result


def test_reference_case_kept_ids_and_targets(case, prepared):
    out, _ = prepared
    s = read_samples(out)
    assert s.ann_id.tolist() == case["kept_ids"]
    for i, ann_id in enumerate(s.ann_id.tolist()):
        t = case["targets"][ann_id]
        np.testing.assert_allclose(s.corners_norm[i], t["gt_corners"], atol=1e-5)
        np.testing.assert_allclose(s.box_norm[i], t["2d_bbx"], atol=1e-5)
        np.testing.assert_allclose(s.depth_virtual[i], t["gt_depths"], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(s.letterbox[i, :3], [t["scale"], t["pad_left"], t["pad_top"]], rtol=1e-6)
        assert (s.width[s.image_index[i]], s.height[s.image_index[i]]) == tuple(t["image_wh"])
    assert set(s.box_source) == {"annotated"}
    assert set(s.dataset) == {"Synthetic"} and set(s.split) == {"test"}


def test_reference_case_annotation_json(case, prepared):
    out, _ = prepared
    data = json.loads((out / "annotations" / "Synthetic_test.json").read_text())
    original = {a["id"]: a for a in json.loads(case["input"].read_text())["annotations"]}
    assert [a["id"] for a in data["annotations"]] == case["kept_ids"]
    for a in data["annotations"]:
        exp = case["prepared"][a["id"]]
        np.testing.assert_allclose([[c["u"], c["v"]] for c in a["projected_corners"]],
                                   [[c["u"], c["v"]] for c in exp["projected_corners"]], atol=1e-5)
        np.testing.assert_allclose(a["depth"], exp["depth"], atol=1e-5)
        assert a["quality"] == exp["quality"] and a["bbox2D_tight_source"] == "annotated"
        # corner_order maps bbox3D_cam (Omni3D order, untouched) onto the canonical depths
        assert a["bbox3D_cam"] == original[a["id"]]["bbox3D_cam"]
        np.testing.assert_allclose(np.asarray(a["bbox3D_cam"])[a["corner_order"], 2], a["depth"], atol=1e-12)
        assert set(original[a["id"]]) <= set(a)


def test_reference_case_projection_of_every_annotation(case):
    """With every rule relaxed, all annotations the reference projects come out with its values."""
    cfg = paper_config(qualities=list(QUALITIES), ignore_names=[], truncation_thres=2.0, visibility_thres=-1.0,
                       min_height_frac=-1.0, max_height_frac=1e9, min_area_px=-1.0, max_depth_error=1e9,
                       box_fill="projected")
    f = read_omni3d(case["input"])
    r = process_file(f, cfg)
    ids = f.annotations.ann_id
    # quality for every annotation the reference kept after projection
    for i, ann_id in enumerate(ids.tolist()):
        if ann_id in case["prepared"]:
            assert QUALITIES[r.quality[i]] == case["prepared"][ann_id]["quality"], ann_id
    kept_ids = ids[r.kept].tolist()
    assert len(kept_ids) > 120
    for k, ann_id in enumerate(kept_ids):
        exp = case["prepared"][ann_id]
        np.testing.assert_allclose(r.uv_px[k], [[c["u"], c["v"]] for c in exp["projected_corners"]], atol=1e-5)
        np.testing.assert_allclose(r.depth_m[k], exp["depth"], atol=1e-5)
    assert set(case["prepared"]) - set(ids.tolist()) == set()
    # the reference's projection step drops exactly the z <= 0 and missing-image annotations
    dropped = set(ids.tolist()) - set(case["prepared"])
    assert dropped == {100119, 100151}
    assert not set(kept_ids) & dropped


def test_quality_cases(reference):
    cases = json.loads((reference / "metric_cases.json").read_text())["quality_cases"]
    for c in cases:
        q = quality_index(np.asarray([c["uv"]], dtype=np.float64), np.array([c["W"]]), np.array([c["H"]]))
        assert QUALITIES[q[0]] == c["quality"]


def test_report_counts_every_drop(case, prepared):
    out, result = prepared
    report = json.loads((out / "report.json").read_text())
    row = report["files"][0]
    assert row["annotations"] == 153 and row["kept"] == 66
    assert row["kept"] + sum(row["dropped"].values()) == row["annotations"]
    assert row["dropped"]["missing_image"] == 1 and row["dropped"]["corner_z_le_0"] == 1
    assert row["dropped"]["no_tight_box"] == 4
    assert report["total"]["dropped"] == row["dropped"]
    assert result.manifest["kind"] == "prepared"
    assert result.manifest["inputs"][0]["id"].startswith("sha256:")
    assert result.manifest["params"]["min_area_px"] == 1024
    with h5py.File(out / "samples.h5") as f:
        assert f.attrs["images_root"] == str(case["input"].parent.resolve())
        assert f["corner_order"].dtype == np.int8 and f["K"].shape == (66, 3, 3)


def test_same_input_same_manifest_id(case, prepared, tmp_path):
    _, first = prepared
    again = prepare_case(paper_config(), [case["input"]], case["input"].parent, tmp_path / "again")
    assert again.manifest["id"] == first.manifest["id"]
    other = prepare_case(paper_config(min_area_px=10.0), [case["input"]], case["input"].parent, tmp_path / "other")
    assert other.manifest["id"] != first.manifest["id"]


def test_keys_that_did_nothing_leave_the_id(case, prepared, tmp_path):
    # the paper recipe names a SAM2 checkpoint and a device; under box_fill none/projected neither shapes the data
    _, first = prepared
    cfg = paper_config()
    assert cfg.box_fill != "sam2"
    same = prepare_case(dataclasses.replace(cfg, sam2_checkpoint="sam2.1_hiera_large.pt", device="cuda:3"),
                        [case["input"]], case["input"].parent, tmp_path / "same")
    assert same.manifest["id"] == first.manifest["id"]
    assert same.manifest["params"]["sam2_checkpoint"] == "sam2.1_hiera_large.pt"     # still recorded
    other = prepare_case(dataclasses.replace(cfg, box_fill="none" if cfg.box_fill == "projected" else "projected"),
                         [case["input"]], case["input"].parent, tmp_path / "other")
    assert other.manifest["id"] != first.manifest["id"]


def test_box_fill_projected_and_none(case, tmp_path):
    none = prepare_case(paper_config(box_fill="none"), [case["input"]], case["input"].parent, tmp_path / "none")
    proj = prepare_case(paper_config(box_fill="projected"), [case["input"]], case["input"].parent, tmp_path / "proj")
    n_missing = none.report["total"]["dropped"]["no_tight_box"]
    assert n_missing == 4 and "no_tight_box" not in proj.report["total"]["dropped"]
    filled = proj.report["total"]["box_source"]["projected"]
    assert none.report["total"]["box_source"]["projected"] == 0
    # every missing box reached the box rule with Good quality; filled ones then meet the later rules
    assert 0 < filled <= n_missing
    assert proj.report["total"]["kept"] == none.report["total"]["kept"] + filled
    s = read_samples(tmp_path / "proj")
    rows = s.box_source == "projected"
    assert rows.sum() == filled
    data = json.loads((tmp_path / "proj" / "annotations" / "Synthetic_test.json").read_text())
    by_id = {a["id"]: a for a in data["annotations"]}
    for i in np.flatnonzero(rows):
        a = by_id[int(s.ann_id[i])]
        assert a["bbox2D_tight_source"] == "projected"
        uv = np.array([[c["u"], c["v"]] for c in a["projected_corners"]])
        np.testing.assert_allclose(a["bbox2D_tight"], [*uv.min(0), *uv.max(0)], atol=1e-9)  # Good: inside already
        np.testing.assert_allclose(s.box_px[i], a["bbox2D_tight"], rtol=1e-6)


def test_reference_format_input_gives_the_same_samples(case, prepared, tmp_path):
    """The reference pipeline's output (MoCA3D format) is accepted and gives the same kept rows."""
    src = tmp_path / "Synthetic_test.json"
    src.write_text(case["expected_prepared"].read_text())
    prepare_case(paper_config(), [tmp_path], touch_images(src, tmp_path), tmp_path / "out")
    a, b = read_samples(prepared[0]), read_samples(tmp_path / "out")
    # the two annotations the reference dropped during projection were never going to be kept
    assert a.ann_id.tolist() == b.ann_id.tolist()
    np.testing.assert_array_equal(a.corners_norm, b.corners_norm)


def test_cli_prepare_and_existing_out(case, tmp_path, capsys):
    out = tmp_path / "p"
    args = ["prepare", "--omni3d", str(case["input"]), "--images-root", str(touch_images(case["input"], tmp_path)),
            "--out", str(out),
            "--box-fill", "projected", "prepare.min_area_px=2000"]
    assert main(["--quiet", *args]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["params"]["box_fill"] == "projected" and manifest["params"]["min_area_px"] == 2000
    capsys.readouterr()
    assert main(["--quiet", *args]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "already exists" in err[0]
    assert main(["--quiet", *args, "--overwrite"]) == 0
    assert main(["--quiet", *args[:-1], "--overwrite", "prepare.nope=1"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown key 'prepare.nope'" in err[0]


def test_prepare_never_imports_torch(case, tmp_path):
    # commands.py reads every section's dataclass (config/) for every command: none of them may need torch
    root = touch_images(case["input"], tmp_path)
    args = ["--quiet", "prepare", "--omni3d", str(case["input"]), "--images-root", str(root), "--out",
            str(tmp_path / "p"), "--box-fill", "projected"]
    script = ("import sys\nfrom moca3d_cli.cli import main\n"
              f"assert main({args!r}) == 0\nassert main(['--quiet', 'config', 'demo_model']) == 0\n"
              "assert 'torch' not in sys.modules, 'torch imported'\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]


def test_recipe_thresholds_are_required():
    with pytest.raises(TypeError):
        PrepareConfig(qualities=["Good"])


def test_kept_counts_next_to_the_reference(case, tmp_path, capsys):
    """A file named as one of the reference's training sources is shown against its count; others have none."""
    from moca3d_cli.data.reference_counts import REFERENCE_KEPT

    assert sum(REFERENCE_KEPT["train"].values()) == 363_943
    folder = tmp_path / "in"
    folder.mkdir()
    shutil.copy(case["input"], folder / "KITTI_train.json")
    shutil.copy(case["input"], folder / "Synthetic_val.json")
    data = json.loads((folder / "Synthetic_val.json").read_text())
    for a in data["annotations"]:
        a["id"] += 10**6        # ids must be unique across files
    (folder / "Synthetic_val.json").write_text(json.dumps(data))
    result = prepare_case(paper_config(), [folder], touch_images(case["input"], folder), tmp_path / "out")
    rows = {(r["source"], r["split"]): r for r in result.report["files"]}
    assert rows[("KITTI", "train")]["reference_kept"] == 4435
    assert rows[("Synthetic", "val")]["reference_kept"] is None
    assert result.report["total"]["reference_kept"] is None       # not every file has a reference count
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    assert saved["files"] == result.report["files"]
    kept = rows[("KITTI", "train")]["kept"]
    assert f"4,435 ({100 * kept / 4435:.0f} %)" in capsys.readouterr().out
