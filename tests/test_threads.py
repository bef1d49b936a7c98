"""Torch threads: `--threads N` on a stage, and the automatic count from the cores free to the process."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from moca3d_cli.cli import main
from moca3d_cli.devices import _runnable_others, auto_threads, configure_threads, free_cores
from moca3d_cli.errors import MocaError

ROOT = Path(__file__).resolve().parents[1]
PROBE = "from moca3d_cli.devices import auto_threads, free_cores; print(free_cores(), auto_threads())"


@pytest.fixture
def restore_threads():
    before, env = torch.get_num_threads(), os.environ.get("OMP_NUM_THREADS")
    yield
    torch.set_num_threads(before)
    if env is None:
        os.environ.pop("OMP_NUM_THREADS", None)
    else:
        os.environ["OMP_NUM_THREADS"] = env


def _probe(preexec=None, **env) -> tuple[int, int]:
    run = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, timeout=120,
                         preexec_fn=preexec, env={**os.environ, "PYTHONPATH": str(ROOT), **env})
    assert run.returncode == 0, run.stderr
    free, auto = map(int, run.stdout.split())
    return free, auto


def test_threads_option_sets_torch_threads_in_a_stage(small_pipeline, tmp_path, restore_threads):
    torch.set_num_threads(2)
    rc = main(["cache-features", "--threads", "1", "--prepared", str(small_pipeline.prepared), "--backbone",
               str(small_pipeline.backbone), "--out", str(tmp_path / "features"), "--dry-run", "--quiet"])
    assert rc == 0
    assert torch.get_num_threads() == 1
    assert os.environ["OMP_NUM_THREADS"] == "1"  # and what the stage's subprocesses inherit


def test_an_explicit_omp_num_threads_is_kept(restore_threads):
    os.environ["OMP_NUM_THREADS"] = "3"
    assert configure_threads(None) == 3 and torch.get_num_threads() == 3
    os.environ.pop("OMP_NUM_THREADS")
    n = configure_threads(None)  # automatic again: within the affinity mask
    assert 1 <= n <= len(os.sched_getaffinity(0)) and torch.get_num_threads() == n


def test_threads_option_rejects_zero(capsys):
    assert main(["synth", "unused_out", "--threads", "0"]) == 2
    assert "--threads" in capsys.readouterr().err
    with pytest.raises(MocaError, match="--threads 0"):
        configure_threads(0)


def test_auto_threads_follow_the_affinity_mask():
    core = sorted(os.sched_getaffinity(0))[0]
    free, auto = _probe(preexec=lambda: os.sched_setaffinity(0, {core}))
    assert (free, auto) == (1, 1)
    free_all, _ = _probe()
    assert 1 <= free_all <= len(os.sched_getaffinity(0))


def test_auto_threads_share_the_cores_under_torchrun():
    # More local processes than cores: one thread each, never zero.
    assert _probe(LOCAL_WORLD_SIZE=str(4 * (os.cpu_count() or 1)))[1] == 1


def test_a_busy_process_takes_its_core_out():
    burner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.3)
        assert _runnable_others() >= 1
        assert free_cores() <= max(1, len(os.sched_getaffinity(0)) - 1)
    finally:
        burner.kill()
        burner.wait()


def _worker_threads(_):
    return auto_threads()


def test_one_thread_in_a_dataloader_worker():
    loader = torch.utils.data.DataLoader(list(range(2)), batch_size=None, num_workers=1,
                                         collate_fn=_worker_threads)
    assert list(loader) == [1, 1]
