"""`moca3d boxfill`: the real SAM2 filler (tiny reference checkpoint) on synth data, as one process, in shards,
under torchrun and after a kill; `prepare --boxes` reads the artifact."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from moca3d_cli.artifacts import read_manifest
from moca3d_cli.boxfill.boxes import BOXES_FILE, read_box_table
from moca3d_cli.cli import main
from moca3d_cli.console import set_quiet
from moca3d_cli.data.samples import read_samples
from moca3d_cli.data.synth_scenes import SynthConfig, write_synth
from moca3d_cli.errors import MocaError
from moca3d_cli.stages.boxfill import BoxfillConfig, merge, read_part, run_boxfill

CFG = BoxfillConfig(device="cpu")


def _data(root, images, seed):
    for name in ("sam2_tiny_original.pt", "sam2_tiny_original.yaml"):
        shutil.copy(root["reference"] / "backbones" / name, root["dir"] / name)
    data = root["dir"] / "synth"
    write_synth(SynthConfig(images=images, seed=seed), data)
    return {"ckpt": root["dir"] / "sam2_tiny_original.pt", "data": data, "omni3d": [data / "Omni3D"]}


@pytest.fixture(scope="module")
def setup(reference, tmp_path_factory, one_thread):
    set_quiet(True)
    d = _data({"reference": reference, "dir": tmp_path_factory.mktemp("boxfill")}, images=12, seed=2)
    single = d["data"].parent / "single"
    d["stats"] = run_boxfill(CFG, d["omni3d"], d["data"], d["ckpt"], single)
    d["single"] = single
    yield d
    set_quiet(False)


def _same_table(a_dir, b_dir):
    a, a_attrs = read_box_table(a_dir / BOXES_FILE)
    b, b_attrs = read_box_table(b_dir / BOXES_FILE)
    assert a_attrs == b_attrs
    for name in ("file_name", "ann_id", "image_id", "file_path", "box_px", "ok", "score"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_single_process_completes_every_missing_box(setup):
    table, attrs = read_box_table(setup["single"] / BOXES_FILE)
    manifest = read_manifest(setup["single"], "boxes")
    sam2 = next(i for i in manifest["inputs"] if i["role"] == "sam2")
    assert attrs["checkpoint_sha256"] == sam2["id"].removeprefix("sha256:")
    # every annotation of the synth files without a tight box (and with its image) has exactly one row
    missing = set()
    for path in (setup["data"] / "Omni3D").glob("Syn*_*.json"):
        missing |= {a["id"] for a in json.loads(path.read_text())["annotations"] if min(a["bbox2D_tight"]) < 0}
    assert sorted(table.ann_id.tolist()) == sorted(missing)
    assert table.ok.sum() == setup["stats"]["ok"] > 0
    good = table.box_px[table.ok]
    assert (good[:, 2] > good[:, 0]).all() and (good[:, 3] > good[:, 1]).all()
    assert np.isfinite(table.score[table.ok]).all()
    assert (table.box_px[~table.ok] == -1).all()


def test_three_shards_and_merge_give_the_same_boxes(setup, tmp_path):
    out = tmp_path / "sharded"
    partial = run_boxfill(CFG, setup["omni3d"], setup["data"], setup["ckpt"], out, shard=(0, 3))
    assert partial == {"shards_complete": 1, "shards": 3} and not (out / "manifest.json").exists()
    run_boxfill(CFG, setup["omni3d"], setup["data"], setup["ckpt"], out, shard=(2, 3))
    with pytest.raises(MocaError, match="shards 1 of 3 are not complete"):
        merge(out)
    stats = run_boxfill(CFG, setup["omni3d"], setup["data"], setup["ckpt"], out, shard=(1, 3))  # the last merges
    assert stats["shards"] == 3 and stats["annotations"] == setup["stats"]["annotations"]
    _same_table(setup["single"], out)
    # the same inputs and SAM2 settings: the same artifact id, however it was computed
    assert read_manifest(out, "boxes")["id"] == read_manifest(setup["single"], "boxes")["id"]


def test_resume_after_a_cut_line_gives_the_same_boxes(setup, tmp_path):
    """A kill leaves the part file with complete lines and maybe a cut one: resume trusts only the former."""
    out = tmp_path / "resumed"
    out.mkdir()
    lines = (setup["single"] / "boxes.part.jsonl").read_bytes().splitlines(keepends=True)
    assert len(lines) >= 4                              # header + several images
    (out / "boxes.part.jsonl").write_bytes(b"".join(lines[:3]) + lines[3][:len(lines[3]) // 2])
    with pytest.raises(MocaError, match="pass --resume"):
        run_boxfill(CFG, setup["omni3d"], setup["data"], setup["ckpt"], out)
    run_boxfill(CFG, setup["omni3d"], setup["data"], setup["ckpt"], out, resume=True)
    _same_table(setup["single"], out)
    assert (out / "boxes.part.jsonl").read_bytes() == b"".join(lines)


def test_dry_run_times_sam2_and_writes_nothing(setup, tmp_path):
    out = tmp_path / "dry"
    est = run_boxfill(CFG, setup["omni3d"], setup["data"], setup["ckpt"], out, dry_run=True)
    assert not out.exists()
    assert est["images"] == setup["stats"]["images"] and 1 <= est["timed_images"] <= CFG.dry_run_images
    assert est["seconds_per_image"] > 0
    assert est["estimated_seconds"] == pytest.approx(est["seconds_per_image"] * est["images"])


def test_prepare_from_boxes_and_the_one_step_shortcut(setup, tmp_path):
    args = ["--quiet", "prepare", "--omni3d", str(setup["omni3d"][0]), "--images-root", str(setup["data"]),
            "--recipe", "demo"]
    assert main([*args, "--out", str(tmp_path / "two"), "--boxes", str(setup["single"])]) == 0
    assert main([*args, "--out", str(tmp_path / "one"), "--box-fill", "sam2", "--sam2", str(setup["ckpt"]),
                 "--device", "cpu"]) == 0
    two, one = read_samples(tmp_path / "two"), read_samples(tmp_path / "one")
    assert (two.box_source == "sam2").sum() > 0
    np.testing.assert_array_equal(two.ann_id, one.ann_id)
    np.testing.assert_array_equal(two.box_source, one.box_source)
    np.testing.assert_array_equal(two.box_px, one.box_px)
    table, _ = read_box_table(setup["single"] / BOXES_FILE)
    boxes, ok, found = table.lookup(two.ann_id[two.box_source == "sam2"])
    assert found.all() and ok.all()
    np.testing.assert_array_equal(two.box_px[two.box_source == "sam2"], boxes.astype(np.float32))
    roles = [i["role"] for i in read_manifest(tmp_path / "two", "prepared")["inputs"]]
    assert "boxes" in roles and "sam2" not in roles
    # other thresholds re-run from the same boxes, without SAM2
    t0 = time.perf_counter()
    assert main([*args, "--out", str(tmp_path / "area"), "--boxes", str(setup["single"]),
                 "prepare.min_area_px=4096"]) == 0
    assert time.perf_counter() - t0 < 10
    report = json.loads((tmp_path / "area" / "report.json").read_text())
    assert report["total"]["kept"] < len(two)


def test_prepare_refuses_boxes_made_for_other_files(setup, tmp_path, capsys):
    changed = tmp_path / "Omni3D"
    shutil.copytree(setup["omni3d"][0], changed)
    victim = next(p for p in sorted(changed.glob("Syn*_*.json"))
                  if any(min(a["bbox2D_tight"]) < 0 for a in json.loads(p.read_text())["annotations"]))
    data = json.loads(victim.read_text())
    data["info"] = {"edited": True}
    victim.write_text(json.dumps(data))
    capsys.readouterr()
    rc = main(["--quiet", "prepare", "--omni3d", str(changed), "--images-root", str(setup["data"]), "--recipe",
               "demo", "--out", str(tmp_path / "p"), "--boxes", str(setup["single"])])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1
    assert f"made for another {victim.stem}" in err[0] and "rerun moca3d boxfill" in err[0]
    assert not (tmp_path / "p").exists()
    rc = main(["--quiet", "prepare", "--omni3d", str(setup["omni3d"][0]), "--images-root", str(setup["data"]),
               "--recipe", "demo", "--out", str(tmp_path / "q"), "--boxes", str(setup["single"]),
               "--box-fill", "projected"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1 and "prepare.box_fill is 'projected'" in err[0]


def test_bad_input_is_one_line(setup, tmp_path, capsys):
    capsys.readouterr()
    base = ["--quiet", "boxfill", "--omni3d", str(setup["omni3d"][0]), "--images-root", str(setup["data"]),
            "--sam2", str(setup["ckpt"]), "--device", "cpu"]
    assert main([*base, "--out", str(setup["single"])]) == 1
    assert main([*base, "--out", str(tmp_path / "x"), "--shard", "3/3"]) == 1
    assert main([*base, "--out", str(tmp_path / "y"), "--splits", "training"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and "already exists" in err[0] and "need 0 <= I < N" in err[1] and "--splits" in err[2]
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def _cli(*args):
    return [sys.executable, "-m", "moca3d_cli.cli", "boxfill", *map(str, args)]


def test_torchrun_two_ranks_give_the_same_boxes(setup, tmp_path):
    out = tmp_path / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           *_cli("--omni3d", setup["omni3d"][0], "--images-root", setup["data"], "--sam2", setup["ckpt"],
                 "--out", out, "--device", "cpu")[1:]]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    assert sorted(p.name for p in out.glob("*.json")) == ["boxes-00000-of-00002.json", "boxes-00001-of-00002.json",
                                                          "manifest.json"]
    _same_table(setup["single"], out)


@pytest.mark.slow
def test_sigkill_then_resume_gives_the_same_boxes(reference, tmp_path):
    d = _data({"reference": reference, "dir": tmp_path}, images=40, seed=5)
    whole = tmp_path / "whole"
    run_boxfill(CFG, d["omni3d"], d["data"], d["ckpt"], whole)
    out = tmp_path / "killed"
    args = ("--omni3d", d["omni3d"][0], "--images-root", d["data"], "--sam2", d["ckpt"], "--out", out,
            "--device", "cpu")
    proc = subprocess.Popen(_cli(*args), env={**os.environ, "OMP_NUM_THREADS": "1"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    part = out / "boxes.part.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if part.exists() and part.read_bytes().count(b"\n") >= 3:        # header + 2 images done
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run finished before it could be killed; give it more images"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    _, done, _ = read_part(part)
    total = read_manifest(whole, "boxes")["stats"]["images"]
    assert 2 <= len(done) < total and not (out / "manifest.json").exists()
    assert main(["--quiet", *map(str, _cli(*args, "--resume")[3:])]) == 0
    _same_table(whole, out)
