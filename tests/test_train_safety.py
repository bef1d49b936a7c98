"""`moca3d train` against hostile or broken input: crafted and incomplete resume states, runs killed in
their first epoch, values out of range (issue 14, items 1, 5, 9 and 12)."""

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from contextlib import contextmanager

import pytest
import torch
from test_train import tiny_overrides, tiny_recipe

from moca3d_cli.artifacts import atomic_write, read_manifest
from moca3d_cli.cli import main
from moca3d_cli.errors import MocaError
from moca3d_cli.recipe_loader import dump_yaml, recipe_path
from moca3d_cli.stages.train import LAST_STATE, load_recipe, read_results, resume_recipe, run_train


class _OpensAFile:
    """Unpickling this calls open(marker, "w"): a stand-in for any payload a crafted pickle could run."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return open, (self.marker, "w")


def _train_args(p, out, *extra):
    return ["train", "--prepared", str(p.prepared), "--features", str(p.features), "--out", str(out), *extra]


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert err.startswith("error: "), err
    assert len(err.strip().splitlines()) == 1, err
    return err


def _run_folder_with_state(tmp_path, channels, state) -> object:
    """A run folder as `--stop-after` leaves it (config.yaml, checkpoints/), with `state` as its state file."""
    out = tmp_path / "run"
    (out / "checkpoints").mkdir(parents=True)
    (out / "config.yaml").write_text(dump_yaml(tiny_recipe(channels)))
    torch.save(state, out / LAST_STATE)
    return out


def test_crafted_state_file_runs_nothing(small_pipeline, tmp_path, capsys):
    p = small_pipeline
    # The payload is real: an unrestricted unpickler runs it.
    probe = tmp_path / "probe.state.pt"
    torch.save({"epoch": _OpensAFile(tmp_path / "probe-ran")}, probe)
    torch.load(probe, weights_only=False)
    assert (tmp_path / "probe-ran").exists()

    marker = tmp_path / "payload-ran"
    out = _run_folder_with_state(tmp_path, p.channels, {"epoch": _OpensAFile(marker), "world_size": 1})
    assert main(_train_args(p, out, "--resume")) == 1
    err = _one_line_error(capsys)
    assert f"{out / LAST_STATE}: not a train state this version can read" in err
    assert re.search(r"\(it asks to run (io|builtins)\.open\); nothing was run from it", err), err
    assert not marker.exists()


@pytest.mark.parametrize("state, message", [
    ({"epoch": 0, "world_size": 1}, "not a complete train state (missing 'model')"),
    ([1, 2, 3], "not a train state (a list, not a mapping)"),
])
def test_incomplete_state_file_is_one_line(small_pipeline, tmp_path, capsys, state, message):
    p = small_pipeline
    out = _run_folder_with_state(tmp_path, p.channels, state)
    assert main(_train_args(p, out, "--resume")) == 1
    assert message in _one_line_error(capsys)


def test_truncated_state_file_is_one_line(small_pipeline, tmp_path, capsys):
    p = small_pipeline
    out = _run_folder_with_state(tmp_path, p.channels, {"epoch": torch.zeros(1000)})
    data = (out / LAST_STATE).read_bytes()
    (out / LAST_STATE).write_bytes(data[: len(data) // 2])
    assert main(_train_args(p, out, "--resume")) == 1
    assert "not a train state this version can read" in _one_line_error(capsys)


def _killed_in_first_epoch(p, out):
    """Start `moca3d train` in a subprocess and SIGKILL it once its run folder exists, long before its
    first epoch (4096 samples) can end."""
    cmd = [sys.executable, "-m", "moca3d_cli.cli", *_train_args(p, out, "--recipe", "omni3d_paper", "--quiet"),
           *tiny_overrides(p.channels, epoch_length=4096)]
    proc = subprocess.Popen(cmd, env={**os.environ, "OMP_NUM_THREADS": "1"}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not (out / "config.yaml").is_file():
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "the run never started"
            time.sleep(0.02)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
    assert not (out / LAST_STATE).exists() and not (out / "manifest.json").exists()


def test_run_killed_in_its_first_epoch_can_start_again(small_pipeline, tmp_path, capsys):
    p = small_pipeline
    dead = tmp_path / "dead"
    _killed_in_first_epoch(p, dead)
    again, resumed = tmp_path / "again", tmp_path / "resumed"
    shutil.copytree(dead, again)
    shutil.copytree(dead, resumed)
    capsys.readouterr()

    # Without --resume: the dead run's folder is replaced.
    assert main(_train_args(p, again, "--recipe", "omni3d_paper", *tiny_overrides(p.channels, epochs=1))) == 0
    assert "starting it over in its place" in " ".join(capsys.readouterr().out.split())
    assert read_manifest(again, "train")["stats"]["epochs"] == 1
    assert resume_recipe(again).train.epoch_length == 16          # the new run's config, not the dead one's

    # With --resume: there is nothing to continue, so it starts over (from the run's own config.yaml).
    assert main(_train_args(p, resumed, "--resume", "train.epochs=1", "train.epoch_length=16")) == 0
    assert "starting it over" in " ".join(capsys.readouterr().out.split())
    assert [r["epoch"] for r in read_results(resumed / "results.csv")] == ["0"]
    read_manifest(resumed, "train")


def test_folder_that_is_not_a_dead_run_is_kept(small_pipeline, tmp_path):
    p = small_pipeline
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("mine")
    with pytest.raises(MocaError, match="already exists; pass --resume"):
        run_train(tiny_recipe(p.channels), p.prepared, p.features, mine)
    with pytest.raises(MocaError, match="holds more than a run killed in its first epoch leaves"):
        run_train(tiny_recipe(p.channels), p.prepared, p.features, mine, resume=True)
    assert [q.name for q in mine.iterdir()] == ["notes.txt"]
    # A complete run whose state file is gone is not restarted over its manifest either.
    done = tmp_path / "done"
    (done / "checkpoints").mkdir(parents=True)
    (done / "manifest.json").write_text("{}")
    with pytest.raises(MocaError, match="holds more than"):
        run_train(tiny_recipe(p.channels), p.prepared, p.features, done, resume=True)
    assert (done / "manifest.json").read_text() == "{}"


@pytest.mark.parametrize("override, message", [
    ("train.lr=-1", "train.lr must be > 0, got -1"),
    ("train.lr=0", "train.lr must be > 0, got 0"),
    ("train.lr=.nan", "train.lr must be > 0, got nan"),
    ("train.epochs=0", "train.epochs must be ≥ 1, got 0"),
    ("train.epoch_length=0", "train.epoch_length must be ≥ 1, got 0"),
    ("train.batch_size=0", "train.batch_size must be ≥ 1, got 0"),
    ("train.effective_batch_size=0", "train.effective_batch_size must be ≥ 1, got 0"),
    ("train.effective_batch_size=200", "train.effective_batch_size 200 is not a multiple of train.batch_size 32"),
    ("train.val_samples=0", "train.val_samples must be ≥ 1, got 0"),
    ("train.val_batch_size=0", "train.val_batch_size must be ≥ 1, got 0"),
    ("train.ema_decay=5", "train.ema_decay must be in [0, 1), got 5"),
    ("train.ema_decay=1", "train.ema_decay must be in [0, 1), got 1"),
    ("train.ema_decay=-0.1", "train.ema_decay must be in [0, 1), got -0.1"),
    ("train.weight_decay=-0.01", "train.weight_decay must be in [0, 1), got -0.01"),
    ("train.warmup_epochs=-1", "train.warmup_epochs must be ≥ 0, got -1"),
    ("train.clip_grad_norm=-1", "train.clip_grad_norm must be ≥ 0, got -1"),
    ("train.num_workers=-1", "train.num_workers must be ≥ 0, got -1"),
    ("train.lr_multipliers={box_embedding: 0}", "train.lr_multipliers.box_embedding must be > 0, got 0"),
    ("aug.flip_prob=1.5", "aug.flip_prob must be in [0, 1], got 1.5"),
    ("aug.flip_prob=-0.1", "aug.flip_prob must be in [0, 1], got -0.1"),
    ("aug.rotation_deg=-10", "aug.rotation_deg must be in [0, 180], got -10"),
    ("aug.feature_noise_sigma=-0.01", "aug.feature_noise_sigma must be ≥ 0, got -0.01"),
    ("aug.box_jitter_sigma=-0.01", "aug.box_jitter_sigma must be ≥ 0, got -0.01"),
    ("aug.noise_start_epoch=-1", "aug.noise_start_epoch must be ≥ 0, got -1"),
    ("loss.warmup_threshold=1", "loss.warmup_threshold must be in [0, 1), got 1"),
    ("loss.fine_beta=-0.01", "loss.fine_beta must be ≥ 0, got -0.01"),
    ("loss.start_coarse=-1", "loss.start_coarse must be ≥ 0, got -1"),
    ("loss.sigma_scale=0", "loss.sigma_scale must be > 0, got 0"),
    ("cube_loss.center_weight=-1", "cube_loss.center_weight must be ≥ 0, got -1"),
])
def test_out_of_range_values_refused_at_load(override, message):
    with pytest.raises(MocaError) as exc:
        load_recipe("omni3d_paper", [override])
    text = str(exc.value)
    # one line: the recipe (its name or file, + overrides), the key and its range
    assert f": {message}" in text and text.startswith(("omni3d_paper", str(recipe_path("omni3d_paper")))) \
        and "\n" not in text, text


def test_boundary_values_and_shipped_recipes_load():
    for name in ("omni3d_paper", "demo", "moca3d_cube"):
        load_recipe(name)
    edges = ["train.ema_decay=0", "train.weight_decay=0", "train.warmup_epochs=0", "train.clip_grad_norm=0",
             "train.num_workers=0", "train.epochs=1", "train.val_samples=1", "aug.flip_prob=1", "aug.flip_prob=0",
             "aug.rotation_deg=180"]
    for override in edges:
        load_recipe("omni3d_paper", [override])


def test_out_of_range_on_resume_is_refused_before_the_run_changes(small_pipeline, tmp_path, capsys):
    p = small_pipeline
    out = tmp_path / "run"
    run_train(tiny_recipe(p.channels), p.prepared, p.features, out, stop_after=1)
    before = sorted((q.relative_to(out), q.stat().st_mtime_ns) for q in out.rglob("*"))
    capsys.readouterr()
    assert main(_train_args(p, out, "--resume", "train.ema_decay=5")) == 1
    assert "train.ema_decay must be in [0, 1), got 5" in _one_line_error(capsys)
    assert sorted((q.relative_to(out), q.stat().st_mtime_ns) for q in out.rglob("*")) == before


class _FillsUp:
    """A file that takes `room` bytes, then fails as a full disk does."""

    def __init__(self, f, room: int):
        self.f, self.room = f, room

    def write(self, data) -> int:
        if self.room < len(data):
            raise OSError(28, os.strerror(28))
        self.room -= len(data)
        return self.f.write(data)

    def __getattr__(self, name):
        return getattr(self.f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.f.close()


def _disk_fills_while_saving_the_state(monkeypatch):
    from moca3d_cli.stages.train import rundir

    @contextmanager
    def fills_up(path, mode="wb", **kwargs):
        with atomic_write(path, mode, **kwargs) as f:
            yield _FillsUp(f, 4096)

    monkeypatch.setattr(rundir, "atomic_write", fills_up)


def test_a_full_disk_while_saving_the_state_is_one_oserror_and_no_temporary(tmp_path, monkeypatch):
    from moca3d_cli.artifacts import filesystem_error
    from moca3d_cli.stages.train.rundir import save_state

    _disk_fills_while_saving_the_state(monkeypatch)
    target = tmp_path / "last.state.pt"
    with pytest.raises(OSError) as caught:
        save_state({"weights": torch.zeros(100_000)}, target)
    assert caught.value.errno == 28 and caught.value.filename == str(target)
    assert "\n" not in filesystem_error(caught.value) and list(tmp_path.iterdir()) == []


def test_train_on_a_full_disk_is_one_line_and_a_killed_writers_temporary_is_removed(small_pipeline, tmp_path,
                                                                                    capsys, monkeypatch):
    p = small_pipeline
    out = tmp_path / "run"
    _disk_fills_while_saving_the_state(monkeypatch)
    assert main(_train_args(p, out, "--recipe", "omni3d_paper", *tiny_overrides(p.channels, epochs=1))) == 1
    err = _one_line_error(capsys)
    assert "last.state.pt: cannot write" in err and "free some space" in err, err
    assert not [f for f in (out / "checkpoints").iterdir() if ".tmp-" in f.name]
    monkeypatch.undo()
    dead = out / "checkpoints" / ".last.state.pt.tmp-999999999"     # SIGKILL mid-write leaves one of these
    dead.write_bytes(b"")
    assert main(_train_args(p, out, "--recipe", "omni3d_paper", *tiny_overrides(p.channels, epochs=1))) == 0
    assert not dead.exists()


def test_only_the_temporaries_of_dead_writers_are_removed(tmp_path):
    from moca3d_cli.stages.train.rundir import remove_dead_temporaries

    dead = tmp_path / ".last.state.pt.tmp-999999999"
    mine = tmp_path / f".last.safetensors.tmp-{os.getpid()}"
    alive = tmp_path / f".best.safetensors.tmp-{os.getppid()}"
    kept = tmp_path / "last.state.pt"
    for f in (dead, mine, alive, kept):
        f.write_bytes(b"")
    remove_dead_temporaries(tmp_path)
    assert sorted(f.name for f in tmp_path.iterdir()) == sorted([mine.name, alive.name, kept.name])
