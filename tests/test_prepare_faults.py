"""Structural faults in an Omni3D JSON: one stderr line naming the file/record/field, exit 1, no artifact.

A value of one annotation (or image) that cannot be judged is not structural: it drops the annotations
it concerns under a named, counted reason, and the run goes on (the moved cases at the end).
"""

import copy
import json
import math

import pytest
from image_files import touch_images

from moca3d_cli.cli import main


@pytest.fixture(scope="module")
def good(reference):
    return json.loads((reference / "prepare_case_seed1" / "input.json").read_text())


@pytest.fixture(autouse=True)
def _images(tmp_path, good):
    # the images of `good` exist (empty) under each test's --images-root: prepare drops rows whose image does not
    touch_images(good, tmp_path)


def _run(tmp_path, capsys, content, name="KITTI_train.json"):
    src = tmp_path / name
    src.write_text(content if isinstance(content, str) else json.dumps(content))
    out = tmp_path / "prepared"
    rc = main(["--quiet", "prepare", "--omni3d", str(src), "--images-root", str(tmp_path), "--out", str(out),
               "--box-fill", "none"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1
    assert len(err) == 1, err
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".prepared")]
    assert str(src) in err[0]
    return err[0]


def _with(good, fn):
    data = copy.deepcopy(good)
    fn(data)
    return data


def test_truncated_and_non_json(tmp_path, capsys, good):
    text = json.dumps(good)
    assert "not valid JSON" in _run(tmp_path, capsys, text[: len(text) // 2])
    assert "not valid JSON" in _run(tmp_path, capsys, "hello, not json")
    assert "top level" in _run(tmp_path, capsys, "[1, 2]")


@pytest.mark.parametrize("section", ["images", "annotations"])
def test_missing_section(tmp_path, capsys, good, section):
    msg = _run(tmp_path, capsys, _with(good, lambda d: d.pop(section)))
    assert f"field '{section}' is missing" in msg


@pytest.mark.parametrize("mutate, record, field", [
    (lambda d: d["annotations"][3].update(bbox3D_cam=[[0, 0, 1]] * 7), "annotation 100004", "bbox3D_cam"),
    (lambda d: d["annotations"][3].update(bbox3D_cam="corners"), "annotation 100004", "bbox3D_cam"),
    (lambda d: d["annotations"][5].update(bbox3D_cam=[[0, 0, "1"]] * 8), "annotation 100006", "bbox3D_cam"),
    (lambda d: d["images"][2].update(K=[[1, 0, 0], [0, 1, 0]]), "image 1002", "K"),
    (lambda d: d["images"][2].update(K=[[1, 0, 0], [0, 1, "0"], [0, 0, 1]]), "image 1002", "K"),
    (lambda d: d["annotations"][1].update(id=100001), "annotation 100001", "id"),
    (lambda d: d["images"][4].update(id=1000), "image 1000", "id"),
    (lambda d: d["annotations"][2].update(image_id="1000"), "annotation 100003", "image_id"),
    (lambda d: d["annotations"][2].update(id=100003.5), "annotation #2", "id"),
    (lambda d: d["annotations"][2].pop("bbox3D_cam"), "annotation 100003", "bbox3D_cam"),
    (lambda d: d.update(annotations={"a": 1}), None, "annotations"),
])
def test_wrong_types(tmp_path, capsys, good, mutate, record, field):
    data = json.loads(json.dumps(good).replace("NaN", "0"))
    mutate(data)
    msg = _run(tmp_path, capsys, json.dumps(data, allow_nan=True))
    assert f"field '{field}'" in msg
    if record:
        assert record in msg


def test_duplicate_ids_across_files(tmp_path, capsys, good):
    a, b = tmp_path / "A_train.json", tmp_path / "B_train.json"
    a.write_text(json.dumps(good))
    b.write_text(json.dumps(good))
    rc = main(["--quiet", "prepare", "--omni3d", str(tmp_path), "--images-root", str(tmp_path),
               "--out", str(tmp_path / "out"), "--box-fill", "none"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and "unique across files" in err[0] and "B_train.json" in err[0]
    assert not (tmp_path / "out").exists()


def test_bad_inputs_on_the_command_line(tmp_path, capsys, good):
    (tmp_path / "X_train.json").write_text(json.dumps(good))
    cases = [
        (["--omni3d", str(tmp_path / "nope.json"), "--images-root", str(tmp_path)], "not found"),
        (["--omni3d", str(tmp_path), "--images-root", str(tmp_path / "nope")], "--images-root"),
        (["--omni3d", str(tmp_path), "--images-root", str(tmp_path), "--box-fill", "sam2"], "--sam2"),
        (["--omni3d", str(tmp_path), "--images-root", str(tmp_path), "--box-fill", "magic"], "box_fill"),
        (["--omni3d", str(tmp_path), "--images-root", str(tmp_path), "--splits", "val"], "no annotation file"),
        (["--omni3d", str(tmp_path), "--images-root", str(tmp_path), "--splits", "dev"], "prepare.splits"),
    ]
    for args, needle in cases:
        # the paper recipe completes boxes with SAM2; a case's own --box-fill comes later and wins
        rc = main(["--quiet", "prepare", "--box-fill", "none", *args, "--out", str(tmp_path / "out")])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 1 and len(err) == 1 and needle in err[0], (args, err)
        assert not (tmp_path / "out").exists()


def _image_anns(data, image_id):
    return sum(a["image_id"] == image_id for a in data["annotations"])


# Cases that stopped the run before: now the annotations they concern are counted drops.
@pytest.mark.parametrize("mutate, reason, ann_id", [
    (lambda d: d["images"][2].update(K=[[math.nan, 0, 0], [0, 1, 0], [0, 0, 1]]), "bad_intrinsics", None),
    (lambda d: d["images"][2].update(width="640"), "bad_image_size", None),
    (lambda d: d["annotations"][2].update(truncation="high"), "bad_truncation", 100003),
    # null is Omni3D's 'not available' (like an absent field): the annotation is kept
    (lambda d: (d["annotations"][0].pop("truncation"), d["annotations"][2].update(truncation=None)), None, 100003),
    (lambda d: d["annotations"][4].update(bbox2D_tight=[1, 2, "3", 4]), "bad_tight_box", 100005),
    (lambda d: d["annotations"][2].update(valid3D="yes"), "bad_valid3D", 100003),
    (lambda d: d["annotations"][2].pop("dimensions"), "bad_dimensions", 100003),
])
def test_value_faults_are_counted_drops(tmp_path, capsys, good, mutate, reason, ann_id):
    data = json.loads(json.dumps(good).replace("NaN", "0"))
    mutate(data)
    src = tmp_path / "KITTI_train.json"
    src.write_text(json.dumps(data, allow_nan=True))
    out = tmp_path / "prepared"
    rc = main(["--quiet", "prepare", "--omni3d", str(src), "--images-root", str(tmp_path), "--out", str(out),
               "--box-fill", "none"])
    assert rc == 0, capsys.readouterr().err
    report = json.loads((out / "report.json").read_text())
    kept = set(json.loads((out / "annotations" / "KITTI_train.json").read_text())["annotations"][i]["id"]
               for i in range(report["total"]["kept"]))
    if reason is None:
        assert ann_id in kept
        assert not [r for r in report["total"]["dropped"] if r.startswith("bad_")]
    elif ann_id is None:      # an image's value: every annotation on that image
        assert report["total"]["dropped"][reason] == _image_anns(data, 1002)
    else:
        assert report["total"]["dropped"][reason] == 1 and ann_id not in kept
