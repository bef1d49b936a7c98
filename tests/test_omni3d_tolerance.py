"""Per-annotation tolerance, file-level strictness (issue 13.3) and camera/box sanity (issue 14.6).

Each case changes one value of annotation 100003 (kept in the reference case, on image 1001) or of its
image, and asserts it is kept (Omni3D's 'not available', an integral float) or dropped under the
named reason; structural faults stay one error line (tests/test_prepare_faults.py holds more).
"""

import copy
import dataclasses
import json
import math
import subprocess
import sys

import h5py
import numpy as np
import pytest
from image_files import touch_images

from moca3d_cli.cli import main
from moca3d_cli.config.data import PrepareConfig
from moca3d_cli.data.filters import REASONS
from moca3d_cli.data.omni3d import read_omni3d
from moca3d_cli.data.samples import read_samples, write_samples
from moca3d_cli.recipe_loader import load_sections
from moca3d_cli.stages.prepare import process_file

ANN, IMAGE = 2, 1                       # list positions of annotation 100003 and of its image 1001
W, H = 640, 480


@pytest.fixture(scope="module")
def good(reference):
    data = json.loads((reference / "prepare_case_seed1" / "input.json").read_text())
    assert data["annotations"][ANN]["id"] == 100003 and data["images"][IMAGE]["id"] == 1001
    assert (data["images"][IMAGE]["width"], data["images"][IMAGE]["height"]) == (W, H)
    return data


@pytest.fixture(autouse=True)
def _images(tmp_path, good):
    # the images of `good` exist (empty) under each test's --images-root: prepare drops rows whose image does not
    touch_images(good, tmp_path)


def _cfg() -> PrepareConfig:
    return load_sections("omni3d_paper_3src", None, {"prepare": PrepareConfig})["prepare"]


# A case changes one annotation `a` or its image `im` (dicts of a deep copy of the input).
def _ann(field, value):
    return lambda a, im: a.update({field: value})


def _image(field, value):
    return lambda a, im: im.update({field: value})


def _pop(field):
    return lambda a, im: a.pop(field)


def _K(i, j, value):
    def mutate(a, im):
        im["K"][i][j] = value
    return mutate


def _corner(value):
    def mutate(a, im):
        a["bbox3D_cam"][5][1] = value
    return mutate


def _tight(fn):
    return lambda a, im: a.update(bbox2D_tight=fn(a["bbox2D_tight"], im["width"]))


CASES = {
    # booleans: Omni3D's -1 and null are 'not available' (the absent field's value); 0/1 read as false/true
    "valid3D -1": (_ann("valid3D", -1), "kept"),
    "valid3D null": (_ann("valid3D", None), "kept"),
    "valid3D 1": (_ann("valid3D", 1), "kept"),
    "valid3D 0": (_ann("valid3D", 0), "invalid_3d"),
    "valid3D false": (_ann("valid3D", False), "invalid_3d"),
    "valid3D 'yes'": (_ann("valid3D", "yes"), "bad_valid3D"),
    "valid3D 0.5": (_ann("valid3D", 0.5), "bad_valid3D"),
    "behind_camera -1": (_ann("behind_camera", -1), "kept"),
    "behind_camera null": (_ann("behind_camera", None), "kept"),
    "behind_camera true": (_ann("behind_camera", True), "behind_camera"),
    "behind_camera [1]": (_ann("behind_camera", [1]), "bad_behind_camera"),
    # numbers: null = -1 = not available passes; NaN/inf or a non-number can't be judged
    "depth_error null": (_ann("depth_error", None), "kept"),
    "depth_error -1": (_ann("depth_error", -1), "kept"),
    "depth_error 0.9": (_ann("depth_error", 0.9), "depth_error"),
    "depth_error NaN": (_ann("depth_error", math.nan), "bad_depth_error"),
    "depth_error 'x'": (_ann("depth_error", "x"), "bad_depth_error"),
    "visibility NaN": (_ann("visibility", math.nan), "bad_visibility"),
    "visibility null": (_ann("visibility", None), "kept"),
    "truncation Infinity": (_ann("truncation", math.inf), "bad_truncation"),
    "truncation true": (_ann("truncation", True), "bad_truncation"),
    "lidar_pts 12.0": (_ann("lidar_pts", 12.0), "kept"),
    "lidar_pts null": (_ann("lidar_pts", None), "kept"),
    "lidar_pts 0": (_ann("lidar_pts", 0), "lidar_pts"),
    "lidar_pts 1e400": (_ann("lidar_pts", 10 ** 400), "bad_lidar_pts"),
    "segmentation_pts -Infinity": (_ann("segmentation_pts", -math.inf), "bad_segmentation_pts"),
    "category_name null": (_ann("category_name", None), "kept"),
    "category_name 5": (_ann("category_name", 5), "bad_category_name"),
    # vectors of one annotation
    "center_cam 'x'": (_ann("center_cam", "x"), "bad_center_cam"),
    "center_cam 2 long": (_ann("center_cam", [1.0, 2.0]), "bad_center_cam"),
    "center_cam absent": (_pop("center_cam"), "bad_center_cam"),
    "center_cam NaN": (_ann("center_cam", [1.0, math.nan, 20.0]), "bad_center_cam"),
    "dimensions absent": (_pop("dimensions"), "bad_dimensions"),
    "dimensions negative": (_ann("dimensions", [1.0, -1.0, 1.0]), "dimensions"),
    "bbox3D_cam NaN corner": (_corner(math.nan), "bad_bbox3D_cam"),
    "bbox3D_cam null corner": (_corner(None), "bad_bbox3D_cam"),
    # the tight box: absent/null/[]/negative = no box; another type, length or item = a fault
    "bbox2D_tight null": (_ann("bbox2D_tight", None), "no_tight_box"),
    "bbox2D_tight []": (_ann("bbox2D_tight", []), "no_tight_box"),
    "bbox2D_tight -1s": (_ann("bbox2D_tight", [-1, -1, -1, -1]), "no_tight_box"),
    "bbox2D_tight string": (_ann("bbox2D_tight", "403 242 485 272"), "bad_tight_box"),
    "bbox2D_tight 3 long": (_tight(lambda b, w: b[:3]), "bad_tight_box"),
    "bbox2D_tight str item": (_tight(lambda b, w: b[:2] + [str(b[2]), b[3]]), "bad_tight_box"),
    "bbox2D_tight NaN item": (_tight(lambda b, w: b[:2] + [math.nan, b[3]]), "bad_tight_box"),
    "bbox2D_tight past the border within 2%": (_tight(lambda b, w: [b[0], b[1], 1.015 * w, b[3]]), "kept"),
    "bbox2D_tight far outside": (_tight(lambda b, w: [b[0], b[1], 8.0 * w, b[3]]), "box_outside_image"),
    # the image of the annotation
    "width 640.0": (_image("width", float(W)), "kept"),
    "height 480.0": (_image("height", float(H)), "kept"),
    "width 640.5": (_image("width", W + 0.5), "bad_image_size"),
    "width 0": (_image("width", 0), "bad_image_size"),
    "height null": (_image("height", None), "bad_image_size"),
    "width '640'": (_image("width", "640"), "bad_image_size"),
    "file_path 5": (_image("file_path", 5), "bad_file_path"),
    "fy 0": (_K(1, 1, 0.0), "bad_intrinsics"),
    "fx negative": (_K(0, 0, -700.0), "bad_intrinsics"),
    "cx NaN": (_K(0, 2, math.nan), "bad_intrinsics"),
    "K entry null": (_K(2, 2, None), "bad_intrinsics"),
    # ids: an integral float is an integer
    "id 100003.0": (_ann("id", 100003.0), "kept"),
}


def _changed(good, name, i=ANN):
    """The input with case `name` applied to annotation i (and its image)."""
    data = copy.deepcopy(good)
    a = data["annotations"][i]
    im = next(im for im in data["images"] if im["id"] == a["image_id"])
    CASES[name][0](a, im)
    return data


def _result(tmp_path, data):
    src = tmp_path / "KITTI_train.json"
    src.write_text(json.dumps(data, allow_nan=True))
    return process_file(read_omni3d(src), _cfg())


@pytest.mark.parametrize("name", list(CASES))
def test_value_read_as_omni3d_means_it_or_dropped_by_name(tmp_path, good, name):
    expected = CASES[name][1]
    r = _result(tmp_path, _changed(good, name))
    got = "kept" if ANN in r.kept else REASONS[r.reason[ANN]]
    assert got == expected
    # every other annotation is judged exactly as without the change (image faults drop its annotations)
    base = _result(tmp_path, good)
    same_image = np.array([a["image_id"] == 1001 for a in good["annotations"]])
    others = ~same_image if name.split()[0] in ("width", "height", "file_path", "fy", "fx", "cx", "K") else (
        np.arange(len(good["annotations"])) != ANN)
    np.testing.assert_array_equal(r.reason[others], base.reason[others])
    if expected == "kept":
        k = int(np.flatnonzero(r.kept == ANN)[0])
        assert np.isfinite(r.box_px[k]).all() and r.box_px[k, 2] <= W


def test_clipped_box_inside_the_frame(tmp_path, good):
    r = _result(tmp_path, _changed(good, "bbox2D_tight past the border within 2%"))
    k = int(np.flatnonzero(r.kept == ANN)[0])
    assert r.box_px[k, 2] == W


@pytest.mark.parametrize("mutate, needle", [
    (lambda d: d["images"][IMAGE].update(K=[[1, 0, 0], [0, 1, 0]]), "field 'K'"),
    (lambda d: d["annotations"][ANN].update(bbox3D_cam=[[0, 0, 1]] * 8 + [[0, 0, 1]]), "field 'bbox3D_cam'"),
    (lambda d: d["annotations"][ANN].update(bbox3D_cam=[[0, 0]] * 8), "field 'bbox3D_cam'"),
    (lambda d: d["annotations"][ANN + 1].update(id=100003), "duplicates"),
    (lambda d: d["annotations"][ANN].update(image_id="1001"), "field 'image_id'"),
    (lambda d: d.pop("annotations"), "field 'annotations' is missing"),
])
def test_structural_faults_stop_the_run(tmp_path, capsys, good, mutate, needle):
    data = copy.deepcopy(good)
    mutate(data)
    src = tmp_path / "KITTI_train.json"
    src.write_text(json.dumps(data))
    out = tmp_path / "prepared"
    rc = main(["--quiet", "prepare", "--omni3d", str(src), "--images-root", str(tmp_path), "--out", str(out),
               "--box-fill", "none"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and needle in err[0] and str(src) in err[0], err
    assert not out.exists()


def test_faulty_file_gives_finite_samples_and_reports_each_reason(tmp_path, capsys, good):
    """Many faults in one file: exit 0, each counted under its name in report.json and the printed table,
    and samples.h5 holds finite targets only."""
    picks = ["fy 0", "visibility NaN", "bbox2D_tight far outside", "depth_error 'x'", "bbox2D_tight string",
             "dimensions absent"]
    reasons = {CASES[p][1] for p in picks}
    data = copy.deepcopy(good)
    kept = [int(i) for i in _result(tmp_path, good).kept]
    for i, name in zip(kept, picks, strict=False):      # 'fy 0' on the first kept annotation's image
        a = data["annotations"][i]
        CASES[name][0](a, next(im for im in data["images"] if im["id"] == a["image_id"]))
    src = tmp_path / "KITTI_train.json"
    src.write_text(json.dumps(data, allow_nan=True))
    out = tmp_path / "prepared"
    rc = main(["prepare", "--omni3d", str(src), "--images-root", str(tmp_path), "--out", str(out),
               "--box-fill", "none"])
    printed = capsys.readouterr().out
    assert rc == 0
    dropped = json.loads((out / "report.json").read_text())["total"]["dropped"]
    for reason in reasons:
        assert dropped.get(reason), (reason, dropped)
        assert reason in printed.replace("\n", " ") or reason[:10] in printed
    s = read_samples(out)
    for name in ("depth_virtual", "box_norm", "corners_norm", "depth_m", "K"):
        assert np.isfinite(getattr(s, name)).all(), name
    assert ((s.box_norm >= 0) & (s.box_norm <= 1)).all()


def test_samples_refuse_non_finite_rows(tmp_path, good):
    src = tmp_path / "KITTI_train.json"
    src.write_text(json.dumps(good))
    out = tmp_path / "prepared"
    assert main(["--quiet", "prepare", "--omni3d", str(src), "--images-root", str(tmp_path), "--out", str(out),
               "--box-fill", "none"]) == 0
    s = read_samples(out)
    for name in ("depth_virtual", "box_norm", "corners_norm"):
        arr = getattr(s, name).copy()
        arr[3].flat[0] = np.inf if name == "depth_virtual" else np.nan
        bad = dataclasses.replace(s, **{name: arr})
        with pytest.raises(ValueError, match=f"'{name}' is not finite .* annotation {int(s.ann_id[3])}"):
            write_samples(tmp_path / "x.h5", bad)
    write_samples(tmp_path / "ok.h5", s)
    with h5py.File(tmp_path / "ok.h5") as f:
        assert f["depth_virtual"].shape == s.depth_virtual.shape


def test_prepare_imports_neither_scipy_nor_torch(tmp_path, good):
    """prepare without SAM2 loads only what it uses (start-up is most of a small prepare's time)."""
    src = tmp_path / "KITTI_train.json"
    src.write_text(json.dumps(good))
    code = ("import sys; from moca3d_cli.cli import main; "
            f"rc = main(['--quiet', 'prepare', '--omni3d', {str(src)!r}, '--images-root', {str(tmp_path)!r}, "
            f"'--out', {str(tmp_path / 'out')!r}, '--box-fill', 'none']); "
            "print(sorted(m for m in ('scipy', 'torch', 'transformers', 'matplotlib') if m in sys.modules)); "
            "sys.exit(rc)")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip().splitlines()[-1] == "[]"
    assert (tmp_path / "out" / "samples.h5").is_file()
