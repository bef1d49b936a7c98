"""Structural faults in an Omni3D JSON: one stderr line naming the file/record/field, exit 1, no artifact."""

import copy
import json

import pytest

from moca3d_cli.cli import main


@pytest.fixture(scope="module")
def good(reference):
    return json.loads((reference / "prepare_case_seed1" / "input.json").read_text())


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
    (lambda d: d["images"][2].update(K=[[float("nan"), 0, 0], [0, 1, 0], [0, 0, 1]]), "image 1002", "K"),
    (lambda d: d["images"][2].update(width="640"), "image 1002", "width"),
    (lambda d: d["annotations"][1].update(id=100001), "annotation 100001", "id"),
    (lambda d: d["images"][4].update(id=1000), "image 1000", "id"),
    (lambda d: d["annotations"][2].update(image_id="1000"), "annotation 100003", "image_id"),
    (lambda d: d["annotations"][2].update(truncation="high"), "annotation 100003", "truncation"),
    # an optional field left out earlier is fine; the message names the record that is wrong
    (lambda d: (d["annotations"][0].pop("truncation"), d["annotations"][2].update(truncation=None)),
     "annotation 100003", "truncation"),
    (lambda d: d["annotations"][4].update(bbox2D_tight=[1, 2, "3", 4]), "annotation 100005", "bbox2D_tight"),
    (lambda d: d["annotations"][2].update(valid3D="yes"), "annotation 100003", "valid3D"),
    (lambda d: d["annotations"][2].pop("dimensions"), "annotation 100003", "dimensions"),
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
