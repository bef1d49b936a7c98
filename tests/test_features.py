"""`cache-features`: image pipeline, HDF5 store, shards + merge, resume after SIGKILL, bad images."""

import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch
from recipes import letterbox_px, section

from moca3d_cli.artifacts import publish, read_manifest
from moca3d_cli.cli import main
from moca3d_cli.config.data import FeaturesConfig
from moca3d_cli.data.features import FeatureReader
from moca3d_cli.data.images import load_image_rgb, to_model_input
from moca3d_cli.data.samples import SAMPLES_FILE, Samples, write_samples
from moca3d_cli.errors import MocaError
from moca3d_cli.geometry import letterbox
from moca3d_cli.model.backbone import load_backbone
from moca3d_cli.model.random_backbone import make_random_original_checkpoint
from moca3d_cli.stages.cache_features import merge, run_cache_features

ROOT = Path(__file__).resolve().parents[1]
SIZES = [(640, 480), (300, 500), (512, 512), (100, 40), (800, 600), (1242, 375), (37, 61)]
FP32 = section("features", FeaturesConfig, dtype="fp32", num_workers=0, device="cpu")


pytestmark = pytest.mark.usefixtures("one_thread")


def _image(w, h, seed):
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(0, 256, (max(h // 8, 2), max(w // 8, 2), 3), dtype=np.uint8), (w, h))
    cv2.rectangle(img, (w // 4, h // 4), (w // 2, h // 2), (255, 0, 0), -1)
    return img


def make_prepared(tmp_path: Path, sizes=SIZES, name="prepared", recorded=None, file_paths=None,
                  side_px: int | None = None, confine_symlinks: bool = False) -> Path:
    """A prepared artifact written by hand with the samples.h5 schema, one annotation per image
    (`file_paths` replaces the recorded paths of the images written)."""
    root = tmp_path / f"{name}_images"
    files = []
    for i, (w, h) in enumerate(sizes):
        rel = f"src/{i:03d}." + ("jpg" if i % 2 else "png")
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / rel), _image(w, h, i))
        files.append(rel)
    n = len(sizes)
    widths = np.array([w for w, _ in (recorded or sizes)])
    heights = np.array([h for _, h in (recorded or sizes)])
    z = np.zeros
    samples = Samples(
        ann_id=np.arange(n, dtype=np.int64), image_index=np.arange(n, dtype=np.int64),
        dataset=np.array(["SUNRGBD"] * n), split=np.array(["train"] * n),
        corners_norm=z((n, 8, 2), np.float32), box_norm=z((n, 4), np.float32),
        depth_virtual=np.ones((n, 8), np.float32), depth_m=np.ones((n, 8), np.float32),
        K=np.tile(np.eye(3, dtype=np.float32), (n, 1, 1)),
        bbox3d_cam=z((n, 8, 3), np.float32), corner_order=np.tile(np.arange(8, dtype=np.int8), (n, 1)),
        letterbox=np.tile(np.float32([1, 0, 0, 0]), (n, 1)), box_px=z((n, 4), np.float32),
        box_source=np.array(["annotated"] * n),
        file_path=np.array(file_paths or files), width=widths, height=heights, image_id=np.arange(n, dtype=np.int64),
        images_root=str(root), letterbox_px=side_px or letterbox_px(), confine_symlinks=confine_symlinks)
    out = tmp_path / name
    with publish(out, "prepared", {"test": True}, []) as pub:
        write_samples(pub.path / SAMPLES_FILE, samples)
    return out


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    return make_random_original_checkpoint(tmp_path_factory.mktemp("ckpt") / "dinov3_tiny.pth", seed=3)


@pytest.fixture(scope="module")
def single(tmp_path_factory, tiny_ckpt):
    """One uninterrupted fp32 run, shared by the comparisons."""
    tmp = tmp_path_factory.mktemp("single")
    prepared = make_prepared(tmp)
    run_cache_features(prepared, tiny_ckpt, tmp / "features", FP32)
    return prepared, tmp / "features"


def _all(reader):
    return np.stack([reader[i] for i in range(len(reader))])


def test_store_layout_and_features_equal_a_direct_forward(single, tiny_ckpt):
    prepared, out = single
    manifest = read_manifest(out, "features")
    assert manifest["stats"]["images"] == len(SIZES) and manifest["stats"]["bad_images"] == 0
    assert {i["role"] for i in manifest["inputs"]} == {"prepared", "backbone"}
    reader = FeatureReader(out)
    assert len(reader) == len(SIZES) and reader[0].shape == (64, 32, 32) and reader[0].dtype == np.float16
    assert reader.file_paths.tolist() == [f"src/{i:03d}." + ("jpg" if i % 2 else "png") for i in range(len(SIZES))]
    assert reader.valid.all()
    backbone = load_backbone(tiny_ckpt, device="cpu")
    a = reader.attrs
    assert a["checkpoint_sha256"] == backbone.checkpoint_sha256 and a["image_size"] == 512
    assert a["prepared_id"] == read_manifest(prepared)["id"] and a["mean"] == pytest.approx([0.485, 0.456, 0.406])
    assert a["backbone_family"] == "dinov3" and manifest["params"]["backbone_family"] == "dinov3"
    with h5py.File(out / "features.h5") as f:
        assert f["features"].chunks == (1, 64, 32, 32) and f["features"].compression is None
    root = Path(h5py.File(prepared / SAMPLES_FILE)["/"].attrs["images_root"])
    for i, (w, h) in enumerate(SIZES):
        x = to_model_input(load_image_rgb(root / reader.file_paths[i]), letterbox(w, h, letterbox_px()),
                           backbone.family)
        direct = backbone.features(x[None])[0].numpy().astype(np.float16)
        np.testing.assert_array_equal(reader[i], direct)


def test_reader_pickles_and_works_in_workers(single):
    reader = FeatureReader(single[1])
    first = reader[2]
    clone = pickle.loads(pickle.dumps(reader))
    np.testing.assert_array_equal(clone[2], first)
    loader = torch.utils.data.DataLoader(reader, batch_size=3, num_workers=2, shuffle=False)
    got = torch.cat(list(loader)).numpy()
    np.testing.assert_array_equal(got, _all(reader))


def test_shards_then_merge_equal_a_single_run_and_survive_a_move(single, tiny_ckpt, tmp_path):
    prepared, one = single
    out = tmp_path / "sharded"
    for i in range(3):
        run_cache_features(prepared, tiny_ckpt, out, FP32, shard=(i, 3))
    assert sorted(p.name for p in out.glob("features-*.h5")) == [f"features-0000{i}-of-00003.h5" for i in range(3)]
    assert read_manifest(out, "features")["id"] == read_manifest(one, "features")["id"]
    moved = tmp_path / "elsewhere" / "moved"
    shutil.move(out, moved)
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        reader = FeatureReader(moved)
        np.testing.assert_array_equal(_all(reader), _all(FeatureReader(one)))
        assert reader.file_paths.tolist() == FeatureReader(one).file_paths.tolist()
    finally:
        os.chdir(cwd)
    # Merging again (the explicit command) gives the same store.
    merge(moved)
    np.testing.assert_array_equal(_all(FeatureReader(moved)), _all(FeatureReader(one)))


def test_torchrun_environment_selects_the_shard_and_last_rank_merges(single, tiny_ckpt, tmp_path, monkeypatch):
    prepared, one = single
    out = tmp_path / "ranks"
    for rank in (1, 0):
        monkeypatch.setenv("RANK", str(rank))
        monkeypatch.setenv("WORLD_SIZE", "2")
        run_cache_features(prepared, tiny_ckpt, out, FP32)
    assert (out / "features-00001-of-00002.h5").is_file()
    np.testing.assert_array_equal(_all(FeatureReader(out)), _all(FeatureReader(one)))


def test_merge_refuses_incomplete_shards(single, tiny_ckpt, tmp_path, capsys):
    out = tmp_path / "partial"
    run_cache_features(single[0], tiny_ckpt, out, FP32, shard=(1, 3))
    with pytest.raises(MocaError, match="shards 0, 2 of 3 are not complete"):
        merge(out)
    assert main(["cache-features", "--out", str(out), "--merge"]) == 1
    assert "shards 0, 2 of 3 are not complete" in capsys.readouterr().err
    assert not (out / "manifest.json").exists()


def test_compressed_store_holds_the_same_features(single, tiny_ckpt, tmp_path):
    prepared, one = single
    lzf = section("features", FeaturesConfig, dtype="fp32", num_workers=0, device="cpu", compression="lzf")
    run_cache_features(prepared, tiny_ckpt, tmp_path / "lzf", lzf)
    with h5py.File(tmp_path / "lzf" / "features.h5") as f:
        assert f["features"].compression == "lzf"
    np.testing.assert_array_equal(_all(FeatureReader(tmp_path / "lzf")), _all(FeatureReader(one)))


# a cache-features run in its own process: argv = prepared, backbone, out; the recipe's features with fp32 on CPU
_RUN = """
import dataclasses, sys
from moca3d_cli.recipe_loader import load_sections
from moca3d_cli.stages.cache_features import run_cache_features
from moca3d_cli.config.data import FeaturesConfig
cfg = load_sections("omni3d_paper", None, {{"features": FeaturesConfig}})["features"]
cfg = dataclasses.replace(cfg, dtype="fp32", num_workers={workers}, device="cpu")
run_cache_features(sys.argv[1], sys.argv[2], sys.argv[3], cfg)
"""
_KILLED_RUN = _RUN.format(workers=0)


def test_sigkill_then_resume_is_byte_identical(tiny_ckpt, tmp_path):
    sizes = [(320 + 7 * i, 240 + 5 * i) for i in range(30)]
    prepared = make_prepared(tmp_path, sizes)
    ref = tmp_path / "ref"
    run_cache_features(prepared, tiny_ckpt, ref, FP32)
    out = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_RUN, str(prepared), str(tiny_ckpt), str(out)], env=env)
    progress = out / "features.progress.json"
    deadline = time.time() + 60
    while time.time() < deadline and proc.poll() is None:
        if progress.exists() and json.loads(progress.read_text())["next"] >= 5:
            break
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "manifest.json").exists(), "the run finished before it could be killed"
    done = json.loads(progress.read_text())["next"]
    assert 5 <= done < len(sizes)
    run_cache_features(prepared, tiny_ckpt, out, FP32, resume=True)
    stats = read_manifest(out, "features")["stats"]
    assert stats["computed"] <= len(sizes) - done
    a, b = _all(FeatureReader(out)), _all(FeatureReader(ref))
    assert a.tobytes() == b.tobytes()


_WORKERS_RUN = _RUN.format(workers=2)


def _proc_table() -> dict[int, tuple[int, str, str]]:
    """pid -> (ppid, state, start time) of every process, from /proc."""
    table = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            table[int(entry)] = (int(fields[1]), fields[0], fields[19])
    return table


def _descendants(pid: int) -> dict[int, str]:
    """pid -> start time of every process below `pid` (the start time tells a reused pid apart)."""
    table, found, todo = _proc_table(), {}, [pid]
    while todo:
        parent = todo.pop()
        for child, (ppid, _, start) in table.items():
            if ppid == parent and child not in found:
                found[child] = start
                todo.append(child)
    return found


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_sigkill_leaves_no_worker_forkserver_or_tracker_behind(tiny_ckpt, tmp_path):
    prepared = make_prepared(tmp_path, [(640, 480)] * 300)
    out = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", _WORKERS_RUN, str(prepared), str(tiny_ckpt), str(out)], env=env,
                            stderr=subprocess.DEVNULL)  # the tracker's leaked-semaphore warning after the kill
    progress = out / "features.progress.json"
    children = {}
    try:
        deadline = time.time() + 180  # interpreter and worker start-up on a busy 2-core machine
        while time.time() < deadline and proc.poll() is None:
            # images done means the workers are past their start-up and serving batches
            if progress.exists() and json.loads(progress.read_text())["next"] >= 4:
                children = _descendants(proc.pid)
                break
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert not (out / "manifest.json").exists(), "the run finished before it could be killed"
        assert len(children) >= 3, children  # the forkserver, its 2 workers (and the resource tracker)
        left = children
        deadline = time.time() + 10
        while left and time.time() < deadline:
            time.sleep(0.2)
            table = _proc_table()
            left = {p: s for p, s in children.items() if p in table and table[p][2] == s and table[p][1] not in "ZX"}
        assert not left, f"still running 10 s after the kill: {sorted(left)}"
    finally:
        for pid, start in children.items():  # never leave them to the next test
            table = _proc_table()
            if pid in table and table[pid][2] == start:
                os.kill(pid, signal.SIGKILL)


def test_bad_images_are_named_and_only_skipped_on_request(tiny_ckpt, tmp_path):
    prepared = make_prepared(tmp_path, SIZES[:4])
    root = tmp_path / "prepared_images"
    (root / "src/001.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    (root / "src/002.png").unlink()
    with pytest.raises(MocaError, match=r"2 image\(s\) could not be used: .*src/001.jpg: not a decodable image.*"
                                         r"src/002.png: cannot read image"):
        run_cache_features(prepared, tiny_ckpt, tmp_path / "f", FP32)
    assert not (tmp_path / "f" / "manifest.json").exists()
    skip = section("features", FeaturesConfig, dtype="fp32", num_workers=0, device="cpu", skip_bad_images=True)
    run_cache_features(prepared, tiny_ckpt, tmp_path / "f", skip, resume=True)
    stats = read_manifest(tmp_path / "f", "features")["stats"]
    assert stats["bad_images"] == 2 and [b["file_path"] for b in stats["bad"]] == ["src/001.jpg", "src/002.png"]
    assert stats["computed"] == 0  # the two good images were done by the failed run
    assert FeatureReader(tmp_path / "f").valid.tolist() == [True, False, False, True]


def test_decoded_size_must_match_the_annotation(tiny_ckpt, tmp_path):
    prepared = make_prepared(tmp_path, [(64, 48), (80, 60)], recorded=[(64, 48), (60, 80)])
    with pytest.raises(MocaError, match=r"src/001.jpg: decoded size 80x60 differs from the annotation's .* 60x80"):
        run_cache_features(prepared, tiny_ckpt, tmp_path / "f", FP32)


def test_fp16_overflow_names_the_image(tmp_path):
    ckpt = make_random_original_checkpoint(tmp_path / "hot.pth")
    sd = torch.load(ckpt, weights_only=True)
    sd["norm.weight"] = sd["norm.weight"] * 1e6
    torch.save(sd, ckpt)
    prepared = make_prepared(tmp_path, [(64, 48)])
    with pytest.raises(MocaError, match=r"src/000.png: feature magnitude .* overflows float16"):
        run_cache_features(prepared, ckpt, tmp_path / "f", FP32)


def test_refuses_wrong_artifact_and_other_backbone(single, tiny_ckpt, tmp_path):
    prepared, one = single
    with pytest.raises(MocaError, match="is a 'features' artifact, expected 'prepared'"):
        run_cache_features(one, tiny_ckpt, tmp_path / "x", FP32)
    out = tmp_path / "started"
    run_cache_features(prepared, tiny_ckpt, out, FP32, shard=(0, 2))
    other = make_random_original_checkpoint(tmp_path / "other.pth", seed=9)
    with pytest.raises(MocaError, match="attribute 'checkpoint_sha256'"):
        run_cache_features(prepared, other, out, FP32, shard=(1, 2))
    # the same images prepared for a 256 letterbox: a shard of other-sized features
    smaller = make_prepared(tmp_path / "small", side_px=256)
    with pytest.raises(MocaError, match="attribute 'image_size'"):
        run_cache_features(smaller, tiny_ckpt, out, FP32, shard=(1, 2))
    with pytest.raises(MocaError, match="already exists"):
        run_cache_features(prepared, tiny_ckpt, one, FP32)


def test_cli_runs_the_stage_and_dry_run_writes_nothing(tiny_ckpt, tmp_path, capsys):
    prepared = make_prepared(tmp_path, SIZES[:3])
    dry = tmp_path / "dry"
    assert main(["cache-features", "--prepared", str(prepared), "--backbone", str(tiny_ckpt), "--out", str(dry),
                 "--device", "cpu", "--dry-run"]) == 0
    assert "3 images" in capsys.readouterr().out and not dry.exists()
    out = tmp_path / "cli"
    assert main(["cache-features", "--prepared", str(prepared), "--backbone", str(tiny_ckpt), "--out", str(out),
                 "--device", "cpu", "--dtype", "bf16", "--batch-size", "2", "features.num_workers=1"]) == 0
    reader = FeatureReader(out)
    assert reader.attrs["compute_dtype"] == "bf16" and len(reader) == 3
    assert main(["cache-features", "--prepared", str(out), "--backbone", str(tiny_ckpt),
                 "--out", str(tmp_path / "y")]) == 1
    assert "expected 'prepared'" in capsys.readouterr().err


@pytest.mark.parametrize("how", ["dotdot", "absolute", "symlink", "fifo"])
def test_file_path_outside_images_root_is_refused(tiny_ckpt, tmp_path, capsys, how):
    root = tmp_path / "prepared_images"
    outside = tmp_path / "outside.png"
    cv2.imwrite(str(outside), _image(64, 48, 0))  # a real image: only the path is wrong
    escape = {"dotdot": "../outside.png", "absolute": str(outside), "symlink": "src/link.png",
              "fifo": "src/fifo.png"}[how]
    # a symlink out is refused when prepare confined them (prepare.confine_symlinks); followed otherwise (below)
    prepared = make_prepared(tmp_path, [(64, 48), (64, 48)], file_paths=["src/000.png", escape],
                             confine_symlinks=how == "symlink")
    if how == "symlink":
        (root / escape).symlink_to(outside)
    elif how == "fifo":
        os.mkfifo(root / escape)  # inside the root, but reading it would block forever
    out = tmp_path / "features"
    rc = main(["--quiet", "cache-features", "--prepared", str(prepared), "--backbone", str(tiny_ckpt),
               "--out", str(out), "--device", "cpu"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and len(err) == 1, err
    assert "samples.h5: image row 1" in err[0] and repr(escape) in err[0]
    assert ("not a regular file" if how == "fifo" else "outside the images root") in err[0]
    assert not out.exists()


def test_a_symlink_inside_the_root_is_followed_unless_prepare_confined_them(tiny_ckpt, tmp_path):
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    cv2.imwrite(str(outside / "001.png"), _image(64, 48, 1))
    prepared = make_prepared(tmp_path, [(64, 48), (64, 48)], file_paths=["src/000.png", "linked/001.png"])
    (tmp_path / "prepared_images" / "linked").symlink_to(outside, target_is_directory=True)
    assert main(["--quiet", "cache-features", "--prepared", str(prepared), "--backbone", str(tiny_ckpt),
                 "--out", str(tmp_path / "features"), "--device", "cpu"]) == 0
    assert len(FeatureReader(tmp_path / "features")) == 2
