"""Every write inside --out, and filesystem faults as one line (issue 23 item 2): an --out that is a file, a
symlink, read-only or on a full disk names itself, leaves no half artifact, and what was there before stays
usable (a complete artifact stays complete, a started store resumes)."""

import os
import shutil
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import pytest
from image_files import touch_images

from moca3d_cli.artifacts import read_manifest
from moca3d_cli.cli import main

CASE = Path(__file__).resolve().parent / "fixtures" / "prepare_case_seed1" / "input.json"


@pytest.fixture
def case(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    src = tmp_path / "data" / "Synthetic_test.json"
    src.parent.mkdir()
    shutil.copy(CASE, src)
    return src, touch_images(src, src.parent)


def _prepare(case, out, *extra) -> int:
    src, root = case
    return main(["--quiet", "prepare", "--omni3d", str(src), "--images-root", str(root), "--out", str(out),
                 "--box-fill", "none", *extra])


def _one_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "Traceback" not in err[0], err
    return err[0]


def _leftovers(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if ".tmp-" in p.name or ".old-" in p.name]


@contextmanager
def _mount(target: Path, *args: str):
    target.mkdir(parents=True, exist_ok=True)
    run = subprocess.run(["mount", *args, str(target)], capture_output=True, text=True)
    if run.returncode != 0:
        pytest.skip(f"cannot mount here ({run.stderr.strip() or run.returncode}); the test needs root and mount")
    try:
        yield target
    finally:
        subprocess.run(["umount", "-l", str(target)], capture_output=True)


def test_out_that_is_a_file(case, tmp_path, capsys):
    out = tmp_path / "out"
    out.write_text("mine")
    assert _prepare(case, out) == 1
    assert "is not a folder" in _one_error(capsys) and out.read_text() == "mine"
    assert _prepare(case, out / "sub") == 1
    assert "not a folder" in _one_error(capsys)


def test_out_that_is_a_symlink_is_not_replaced(case, tmp_path, capsys):
    target = tmp_path / "real"
    target.mkdir()
    link = tmp_path / "out"
    link.symlink_to(target, target_is_directory=True)
    assert _prepare(case, link, "--overwrite") == 1
    assert "symbolic link" in _one_error(capsys)
    assert link.is_symlink() and os.readlink(link) == str(target) and not any(target.iterdir())


def test_read_only_out(case, tmp_path, capsys):
    ro = tmp_path / "ro"
    (tmp_path / "src").mkdir()
    with _mount(ro, "--bind", "-o", "ro", str(tmp_path / "src")):
        assert _prepare(case, ro / "prepared") == 1       # the folder --out goes in is read-only
        assert "Read-only file system" in _one_error(capsys)
        assert _prepare(case, ro) == 1                    # --out itself is a read-only mount
        assert str(ro) in _one_error(capsys)
        assert not any(ro.iterdir())
    assert not _leftovers(tmp_path)


def _fill(folder: Path, leave_bytes: int) -> None:
    """Fill the filesystem of `folder` until about `leave_bytes` are free."""
    st = os.statvfs(folder)
    free = st.f_bavail * st.f_frsize
    with open(folder / "filler", "wb") as f:
        f.write(b"\0" * max(free - leave_bytes, 0))


def test_a_full_disk_keeps_the_previous_artifact(case, tmp_path, capsys):
    disk = tmp_path / "disk"
    with _mount(disk, "-t", "tmpfs", "-o", "size=4m", "tmpfs"):
        out = disk / "prepared"
        assert _prepare(case, out) == 0
        before = read_manifest(out)
        _fill(disk, 16 << 10)
        assert _prepare(case, out, "--overwrite", "prepare.min_area_px=10") == 1
        line = _one_error(capsys)
        assert "No space left on device" in line and "--resume" in line, line
        assert read_manifest(out) == before and not _leftovers(disk)
        assert main(["--quiet", "status", str(out)]) == 0
        (disk / "filler").unlink()
        assert _prepare(case, out, "--overwrite", "prepare.min_area_px=10") == 0
        assert read_manifest(out)["id"] != before["id"]


def test_a_full_disk_during_cache_features_is_one_line_and_resumable(tmp_path, capsys):
    from test_features import FP32, make_prepared

    from moca3d_cli.data.features import FeatureReader
    from moca3d_cli.model.random_backbone import make_random_original_checkpoint
    from moca3d_cli.stages.cache_features import run_cache_features

    ckpt = make_random_original_checkpoint(tmp_path / "dinov3_tiny.pth", seed=3)
    prepared = make_prepared(tmp_path, [(64, 48)] * 6)
    ref = tmp_path / "ref"
    run_cache_features(prepared, ckpt, ref, FP32)
    disk = tmp_path / "disk"
    size = (ref / "features.h5").stat().st_size
    with _mount(disk, "-t", "tmpfs", "-o", "size=4m", "tmpfs"):
        _fill(disk, size // 2)
        code = ("import sys, dataclasses; from moca3d_cli.cli import main; sys.exit(main(['--quiet', "
                f"'cache-features', '--prepared', {str(prepared)!r}, '--backbone', {str(ckpt)!r}, '--out', "
                f"{str(disk / 'features')!r}, '--device', 'cpu', 'features.dtype=fp32', 'features.num_workers=0']))")
        # in a child: a segfault there would fail this test instead of ending the test run
        run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
        assert run.returncode == 1, (run.returncode, run.stderr[-2000:])
        err = run.stderr.strip().splitlines()
        assert len(err) == 1 and "No space left on device" in err[0], err
        assert not (disk / "features" / "manifest.json").exists()
        (disk / "filler").unlink()
        assert main(["--quiet", "cache-features", "--prepared", str(prepared), "--backbone", str(ckpt), "--out",
                     str(disk / "features"), "--device", "cpu", "features.dtype=fp32", "features.num_workers=0",
                     "--resume"]) == 0, capsys.readouterr().err
        a = FeatureReader(disk / "features")
        b = FeatureReader(ref)
        assert all((a[i] == b[i]).all() for i in range(len(b)))


def test_a_plain_folder_as_checkpoint_is_not_hashed(tmp_path, capsys, small_pipeline, monkeypatch):
    """`eval --checkpoint .` in a dataset folder: one line, no checksum written anywhere near it."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    data = tmp_path / "dataset"
    data.mkdir()
    for i in range(5):
        (data / f"{i}.jpg").write_bytes(b"x" * 10)
    p = small_pipeline
    rc = main(["--quiet", "eval", "--checkpoint", str(data), "--features", str(p.features), "--prepared",
               str(p.prepared), "--out", str(tmp_path / "eval")])
    assert rc == 1
    assert str(data) in _one_error(capsys)
    assert sorted(q.name for q in data.iterdir()) == [f"{i}.jpg" for i in range(5)]
    assert not (tmp_path / "cache").exists()
    assert not (tmp_path / "eval").exists()


def test_hub_ids_that_climb_are_one_line(tmp_path, capsys):
    import cv2
    import numpy as np

    image = tmp_path / "x.jpg"
    cv2.imwrite(str(image), np.zeros((32, 32, 3), np.uint8))
    for spec in ("org/..", "a..b/name", "org/name:../../etc/passwd", "org/name:/etc/passwd", "-org/name"):
        rc = main(["--quiet", "predict", str(image), "--box", "1,2,3,4", "--checkpoint", spec, "--backbone", spec,
                   "--out", str(tmp_path / "p")])
        assert rc == 1, spec
        line = _one_error(capsys)
        assert spec in line, line


def test_synth_ranges_are_one_line(tmp_path, capsys):
    for args, needle in ((["--images", "1000000000"], "--images must be between"),
                         (["--seed", "-1"], "--seed must be between")):
        assert main(["--quiet", "synth", str(tmp_path / "s"), *args]) == 1
        assert needle in _one_error(capsys)
        assert not (tmp_path / "s").exists()


def test_viz_out_folder_gets_the_picture_in_it(tmp_path, capsys, small_pipeline):
    from moca3d_cli.data.samples import read_samples

    ann = int(read_samples(small_pipeline.prepared).ann_id[0])
    folder = tmp_path / "pics"
    folder.mkdir()
    assert main(["--quiet", "viz", str(small_pipeline.prepared), "--ann-id", str(ann), "--out", str(folder)]) == 0
    assert (folder / f"viz_ann{ann}.png").is_file()
