"""prepare writes inside --out only and lists only images inside --images-root (issue 23 items 2 and 5,
issue 32 item 1).

`info.name` names the prepared `annotations/<name>_<split>.json`, so a name that is absolute, climbs or holds
a `/` is refused; a `file_path` that leaves the root as written (`../`, absolute) or names no file is a
counted drop; symlinks inside the root are followed (Omni3D's datasets/ of symlinked sources), unless
`prepare.confine_symlinks` is on; checksums of the inputs are cached under $XDG_CACHE_HOME/moca3d, never
beside them.
"""

import copy
import json
import os
from pathlib import Path

import numpy as np
import pytest
from image_files import touch_images

from moca3d_cli.cli import main
from moca3d_cli.data.samples import read_samples


@pytest.fixture(scope="module")
def good(reference):
    return json.loads((reference / "prepare_case_seed1" / "input.json").read_text())


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))


def _prepare(src, root, out, *extra):
    return main(["--quiet", "prepare", "--omni3d", str(src), "--images-root", str(root), "--out", str(out),
                 "--box-fill", "none", *extra])


@pytest.mark.parametrize("name", ["ABSOLUTE", "../../evil", "a/b", "..", ".hidden", ""])
def test_info_name_that_is_not_one_file_name_is_refused(tmp_path, capsys, good, name):
    data = copy.deepcopy(good)
    data["info"]["name"] = str(tmp_path / "evil") if name == "ABSOLUTE" else name
    inputs = tmp_path / "in" / "deep"
    inputs.mkdir(parents=True)
    src = inputs / "annotations.json"           # not <Source>_<split>.json: info.name is what names it
    src.write_text(json.dumps(data))
    root = touch_images(data, tmp_path / "images")
    before = {p for p in tmp_path.rglob("*")}
    assert _prepare(src, root, tmp_path / "out") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "info.name" in err[0], err
    created = {p for p in tmp_path.rglob("*")} - before
    assert not [p for p in created if p.name.endswith("_test.json")], created


def test_a_plain_info_name_names_the_prepared_file(tmp_path, good):
    src = tmp_path / "annotations.json"
    data = copy.deepcopy(good)
    data["info"]["name"] = "My Source-2.v1"
    src.write_text(json.dumps(data))
    assert _prepare(src, touch_images(data, tmp_path), tmp_path / "out") == 0
    assert (tmp_path / "out" / "annotations" / "My Source-2.v1_test.json").is_file()


def _escape(data, root, outside, how):
    """Point the first image's file_path out of `root` (or at nothing); returns that image's id."""
    image = data["images"][0]
    target = outside / "stolen.jpg"
    target.write_bytes(b"not yours")
    if how == "dotdot":
        image["file_path"] = os.path.relpath(target, root)
    elif how == "absolute":
        image["file_path"] = str(target)
    elif how == "symlink":
        (root / "link.jpg").symlink_to(target)
        image["file_path"] = "link.jpg"
    elif how == "folder_symlink":
        (root / "linked").symlink_to(outside, target_is_directory=True)
        image["file_path"] = "linked/stolen.jpg"
    else:
        image["file_path"] = "Synthetic/images/not_there.jpg"
    return image["id"]


@pytest.mark.parametrize("how, reason", [("dotdot", "image_outside_root"), ("absolute", "image_outside_root"),
                                         ("missing", "image_not_found")])
@pytest.mark.parametrize("confine", [False, True])
def test_a_file_path_outside_the_root_or_missing_is_a_counted_drop(tmp_path, good, how, reason, confine):
    data = copy.deepcopy(good)
    root = touch_images(data, tmp_path / "root")
    outside = tmp_path / "outside"
    outside.mkdir()
    image_id = _escape(data, root, outside, how)
    n_on_image = sum(a["image_id"] == image_id for a in data["annotations"])
    src = tmp_path / "Synthetic_test.json"
    src.write_text(json.dumps(data))
    out = tmp_path / "out"
    assert _prepare(src, root, out, f"prepare.confine_symlinks={str(confine).lower()}") == 0
    report = json.loads((out / "report.json").read_text())
    assert 0 < report["total"]["dropped"][reason] <= n_on_image
    s = read_samples(out)
    for file_path in s.file_path:
        assert os.path.isfile(os.path.join(root, file_path)) and not os.path.isabs(file_path), file_path
        assert not os.path.normpath(file_path).startswith(".."), file_path
    assert data["images"][0]["file_path"] not in list(s.file_path)


@pytest.mark.parametrize("how", ["symlink", "folder_symlink"])
def test_symlinks_inside_the_root_are_followed_unless_confined(tmp_path, good, how):
    data = copy.deepcopy(good)
    root = touch_images(data, tmp_path / "root")
    outside = tmp_path / "outside"
    outside.mkdir()
    image_id = _escape(data, root, outside, how)
    src = tmp_path / "Synthetic_test.json"
    src.write_text(json.dumps(data))
    assert _prepare(src, root, tmp_path / "followed") == 0
    followed = read_samples(tmp_path / "followed")
    written = data["images"][0]["file_path"]
    assert written in list(followed.file_path)          # recorded as written, not as the link's target
    row = int(np.flatnonzero(followed.image_id[followed.image_index] == image_id)[0])
    assert followed.image_path(row) == root.resolve() / written
    assert followed.image_path(row).read_bytes() == b"not yours"
    assert _prepare(src, root, tmp_path / "confined", "prepare.confine_symlinks=true") == 0
    report = json.loads((tmp_path / "confined" / "report.json").read_text())
    assert report["total"]["dropped"]["image_outside_root"] > 0
    assert written not in list(read_samples(tmp_path / "confined").file_path)


def test_a_root_of_symlinked_source_folders_prepares_every_annotation(tmp_path, good):
    """Omni3D's own set-up: `ln -s /data/Synthetic datasets/Synthetic` for each source."""
    data = copy.deepcopy(good)
    src = tmp_path / "Synthetic_test.json"
    src.write_text(json.dumps(data))
    real = touch_images(data, tmp_path / "data")
    assert _prepare(src, real, tmp_path / "direct") == 0
    linked = tmp_path / "datasets"
    linked.mkdir()
    for source in {Path(i["file_path"]).parts[0] for i in data["images"]}:
        (linked / source).symlink_to(real / source, target_is_directory=True)
    assert _prepare(src, linked, tmp_path / "linked") == 0
    direct = json.loads((tmp_path / "direct" / "report.json").read_text())["total"]
    via_links = json.loads((tmp_path / "linked" / "report.json").read_text())["total"]
    assert via_links == direct and "image_outside_root" not in via_links["dropped"]
    s = read_samples(tmp_path / "linked")
    assert s.images_root == str(linked.resolve())
    assert list(s.file_path) == list(read_samples(tmp_path / "direct").file_path)
    assert all(s.image_path(r).is_file() for r in range(len(s)))


def test_every_image_missing_is_one_line(tmp_path, capsys, good):
    src = tmp_path / "Synthetic_test.json"
    src.write_text(json.dumps(good))
    (tmp_path / "empty").mkdir()
    assert _prepare(src, tmp_path / "empty", tmp_path / "out") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no annotation kept" in err[0] and "image_not_found" in err[0], err
    assert not (tmp_path / "out").exists()


def test_no_checksum_sidecar_beside_the_inputs(tmp_path, good):
    """The input fingerprint is cached under $XDG_CACHE_HOME/moca3d; the dataset folder stays as it was."""
    inputs = tmp_path / "dataset"
    inputs.mkdir()
    src = inputs / "Synthetic_test.json"
    src.write_text(json.dumps(good))
    touch_images(good, inputs)
    before = sorted(p.relative_to(inputs) for p in inputs.rglob("*"))
    assert _prepare(src, inputs, tmp_path / "out") == 0
    assert sorted(p.relative_to(inputs) for p in inputs.rglob("*")) == before
    assert list((tmp_path / "cache" / "moca3d" / "sha256").iterdir())
    # the cached checksum is used again, and a changed input is hashed again
    assert _prepare(src, inputs, tmp_path / "out2") == 0
    first = json.loads((tmp_path / "out" / "manifest.json").read_text())["inputs"][0]["id"]
    assert json.loads((tmp_path / "out2" / "manifest.json").read_text())["inputs"][0]["id"] == first
    src.write_text(json.dumps(good) + " ")
    assert _prepare(src, inputs, tmp_path / "out3") == 0
    assert json.loads((tmp_path / "out3" / "manifest.json").read_text())["inputs"][0]["id"] != first
