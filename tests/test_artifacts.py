"""Artifacts: atomic publish and writes, content ids, locks on --out, `status` and its checks."""

import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from moca3d_cli.artifacts import (
    atomic_write,
    chain,
    input_ref,
    out_lock,
    publish,
    read_manifest,
    write_atomic,
    write_csv,
    write_manifest,
)
from moca3d_cli.cli import main
from moca3d_cli.errors import MocaError

ROOT = Path(__file__).resolve().parents[1]


def make(path: Path, kind: str = "prepared", params=None, inputs=()) -> Path:
    with publish(path, kind, params or {"x": 1}, list(inputs)) as pub:
        (pub.path / "f.txt").write_text("hi")
    return path


def test_publish_is_atomic_and_id_is_deterministic(tmp_path):
    out = tmp_path / "a"
    with pytest.raises(RuntimeError):
        with publish(out, "prepared", {"x": 1}, []) as pub:
            (pub.path / "f.txt").write_text("hi")
            raise RuntimeError("boom")
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.lock"], "only the lock file stays beside --out"
    ids = [read_manifest(make(tmp_path / name), "prepared")["id"] for name in ("a", "b")]
    assert ids[0] == ids[1]
    with pytest.raises(MocaError, match="expected 'eval'"):
        read_manifest(tmp_path / "a", "eval")


def test_atomic_write_leaves_the_old_file_on_failure(tmp_path):
    target = write_atomic(tmp_path / "t.txt", "old")
    with pytest.raises(RuntimeError):
        with atomic_write(target, "w") as f:
            f.write("half")
            raise RuntimeError("killed")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.txt"], "no temporary file left"
    write_atomic(target, b"new")
    assert target.read_bytes() == b"new"


def test_write_csv_takes_sequences_and_dicts(tmp_path):
    path = write_csv(tmp_path / "t.csv", ["epoch", "loss"], [[0, 1.5], {"epoch": 1, "loss": 0.5}, {"epoch": 2}])
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    assert rows == [["epoch", "loss"], ["0", "1.5"], ["1", "0.5"], ["2", ""]]


HOLD = """
import sys, time
from moca3d_cli.artifacts import out_lock
with out_lock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(60)
"""


def test_a_second_run_on_one_out_fails_at_once_naming_the_holder(tmp_path, capsys):
    out = tmp_path / "synth"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert holder.stdout.readline().strip() == "held"
        t0 = time.perf_counter()
        with pytest.raises(MocaError, match=rf"another moca3d run \(pid {holder.pid}\) is writing it"):
            make(out)
        assert time.perf_counter() - t0 < 5, "the second run does not wait for the first"
        assert main(["synth", str(out), "--images", "1"]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1, err
        assert f"pid {holder.pid}" in err[0]
        assert not out.exists(), "the refused run wrote nothing"
    finally:
        holder.kill()
        holder.wait()
    make(out)  # the holder is gone: its lock went with it
    assert read_manifest(out)["kind"] == "prepared"


def test_the_lock_is_reentrant_within_a_process(tmp_path):
    out = tmp_path / "run"
    with out_lock(out):
        make(out)  # publish inside a stage that already holds the lock on the same --out
    assert (tmp_path / "run.lock").read_text() == "", "the pid is cleared when the run ends"


def test_stale_temp_folders_of_dead_runs_are_removed(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    stale = tmp_path / f".out.tmp-{dead_pid}"
    stale.mkdir()
    (stale / "half.h5").write_bytes(b"x")
    alive = tmp_path / f".out.tmp-{os.getppid()}"   # a live process's: left alone
    alive.mkdir()
    other = tmp_path / f".other.tmp-{dead_pid}"     # another --out's: left alone
    other.mkdir()
    make(tmp_path / "out")
    assert not stale.exists()
    assert alive.exists()
    assert other.exists()


def test_status_reports_stale_upstream(tmp_path):
    make(tmp_path / "up")
    with publish(tmp_path / "down", "features", {}, [input_ref("prepared", tmp_path / "up")]) as pub:
        (pub.path / "g").write_text("2")
    assert [r["state"] for r in chain(tmp_path / "down")] == ["complete", "fresh"]
    assert main(["status", str(tmp_path / "down")]) == 0
    with publish(tmp_path / "up", "prepared", {"x": 2}, [], overwrite=True) as pub:
        (pub.path / "f").write_text("1")
    assert chain(tmp_path / "down")[1]["state"].startswith("stale")
    assert main(["status", str(tmp_path / "down")]) == 1


def _h5_artifact(path: Path) -> Path:
    with publish(path, "features", {}, []) as pub:
        with h5py.File(pub.path / "features.h5", "w") as f:
            f.create_dataset("features", data=np.ones((64, 4, 32, 32), dtype=np.float16))
    return path


def test_status_finds_a_truncated_or_reshaped_hdf5_output(tmp_path, capsys):
    good = _h5_artifact(tmp_path / "good")
    recorded = read_manifest(good)["outputs"][0]
    assert recorded["shapes"] == {"features": [64, 4, 32, 32]}
    assert main(["status", str(good)]) == 0

    cut = _h5_artifact(tmp_path / "cut")
    store = cut / "features.h5"
    os.truncate(store, store.stat().st_size // 2)
    assert chain(cut)[0]["state"].startswith("broken: features.h5 is "), chain(cut)[0]["state"]
    assert main(["status", str(cut)]) == 1

    # same size, other shape (rewritten in place): the recorded shapes tell
    other = _h5_artifact(tmp_path / "other")
    manifest = json.loads((other / "manifest.json").read_text())
    manifest["outputs"][0]["shapes"]["features"] = [65, 4, 32, 32]
    (other / "manifest.json").write_text(json.dumps(manifest))
    assert chain(other)[0]["state"] == ("broken: features.h5 dataset 'features' is [64, 4, 32, 32], the manifest "
                                        "recorded [65, 4, 32, 32]")

    # a broken upstream shows as broken below a complete artifact
    with publish(tmp_path / "down", "train", {}, [input_ref("features", cut)]) as pub:
        (pub.path / "g").write_text("2")
    assert chain(tmp_path / "down")[1]["state"].startswith("broken: features.h5")
    assert main(["status", str(tmp_path / "down")]) == 1


def test_status_of_an_incomplete_features_folder_advises_resume(tmp_path, capsys):
    started = tmp_path / "features"
    started.mkdir()
    (started / "features.h5").write_bytes(b"")
    (started / "features.progress.json").write_text("{}")
    assert main(["status", str(started)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "moca3d cache-features ... --out" in err[0]
    assert err[0].endswith("--resume`")
    plain = tmp_path / "prepared"
    plain.mkdir()
    (plain / "x").write_text("1")
    assert main(["status", str(plain)]) == 1
    assert "--overwrite" in capsys.readouterr().err


def test_a_manifest_input_without_path_is_one_line(tmp_path, capsys):
    art = make(tmp_path / "a")
    manifest = json.loads((art / "manifest.json").read_text())
    manifest["inputs"] = [{"role": "prepared", "id": "abc"}]
    (art / "manifest.json").write_text(json.dumps(manifest))
    assert main(["status", str(art)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: {art / 'manifest.json'}: inputs[0] has no 'path'; the manifest is damaged, rebuild the "
                   f"artifact"]


def test_cli_error_is_one_line(tmp_path, capsys):
    assert main(["status", str(tmp_path / "nope")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "nope" in err[0]


def test_plain_folder_inputs_are_fingerprinted(tmp_path):
    hf = tmp_path / "hf"
    hf.mkdir()
    (hf / "config.json").write_text("{}")
    (hf / "model.safetensors").write_bytes(b"weights")
    ref = input_ref("sam2", hf)
    assert ref["id"].startswith("sha256:")
    make(tmp_path / "p", inputs=[ref])
    assert chain(tmp_path / "p")[1]["state"] == "fresh"
    (hf / "model.safetensors").write_bytes(b"other weights")
    assert chain(tmp_path / "p")[1]["state"].startswith("stale")


def test_write_manifest_in_place_records_outputs(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    (run / "results.csv").write_text("a\n")
    manifest = write_manifest(run, "train", {}, [])
    assert [o["path"] for o in manifest["outputs"]] == ["results.csv"]
    assert sorted(p.name for p in run.iterdir()) == ["manifest.json", "results.csv"]


def test_a_second_prepare_stops_before_reading_anything(tmp_path, capsys):
    """prepare holds its --out lock from the start: the second run does not parse the input first."""
    out = tmp_path / "prepared"
    src = tmp_path / "KITTI_train.json"
    src.write_text("not json: a run that read it would say so")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(out)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert holder.stdout.readline().strip() == "held"
        rc = main(["--quiet", "prepare", "--omni3d", str(src), "--images-root", str(tmp_path), "--out", str(out),
                   "--box-fill", "none"])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 1
        assert len(err) == 1, err
        assert f"pid {holder.pid}" in err[0]
    finally:
        holder.kill()
        holder.wait()
