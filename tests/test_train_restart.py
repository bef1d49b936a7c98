"""Resuming a run checks what it builds on (results.csv), and a torchrun job that loses a worker restarts from
its last checkpoint by itself and ends with the uninterrupted run's weights (issue 23 items 3 and 7)."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from test_train import tiny_overrides, tiny_recipe

from moca3d_cli.errors import MocaError
from moca3d_cli.stages.train import read_results, resume_recipe, run_train


@pytest.fixture(scope="module")
def stopped_run(small_pipeline, tmp_path_factory):
    """A run stopped after its first of two epochs (what a time-limited job leaves)."""
    p = small_pipeline
    out = tmp_path_factory.mktemp("stopped") / "run"
    run_train(tiny_recipe(p.channels, epochs=2), p.prepared, p.features, out, stop_after=1)
    return out


@pytest.mark.parametrize("damage, message", [
    (lambda f: f.unlink(), "not found"),
    (lambda f: f.write_bytes(b"\x00\xff\xfe garbage \x81"), "not UTF-8"),
    (lambda f: f.write_text("epoch,loss\n0,abc\n"), "column 'loss' is not a number"),
    (lambda f: f.write_text("epoch,loss\n"), "has 0 epoch rows"),
    (lambda f: f.write_text("epoch,loss\n3,0.5\n"), "epoch '3' where 0 belongs"),
    (lambda f: f.write_text('epoch,loss\n0,"0.5\n'), "not CSV"),
    (lambda f: f.write_text("epoch,loss\n0,0.5,7\n"), "is not a number"),
])
def test_resume_refuses_a_missing_or_damaged_results_csv(small_pipeline, stopped_run, tmp_path, damage, message):
    p = small_pipeline
    run = tmp_path / "run"
    shutil.copytree(stopped_run, run)
    damage(run / "results.csv")
    before = sorted((q.relative_to(run), q.stat().st_mtime_ns) for q in run.rglob("*"))
    with pytest.raises(MocaError, match=message) as caught:
        run_train(resume_recipe(run), p.prepared, p.features, run, resume=True)
    assert str(run / "results.csv") in str(caught.value) and "\n" not in str(caught.value)
    assert sorted((q.relative_to(run), q.stat().st_mtime_ns) for q in run.rglob("*")) == before


def _workers(agent_pid: int) -> dict[int, int]:
    """rank -> pid of the worker processes below torchrun's agent (their environment names the rank)."""
    found = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            ppid = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
            env = Path(f"/proc/{entry}/environ").read_bytes().split(b"\0")
        except (OSError, IndexError, ValueError):
            continue
        if ppid == agent_pid:
            rank = next((int(v[5:]) for v in env if v.startswith(b"RANK=")), None)
            if rank is not None:
                found[rank] = int(entry)
    return found


def _torchrun(p, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", *extra,
            "-m", "moca3d_cli.cli", "train", "--prepared", str(p.prepared), "--features", str(p.features),
            "--out", str(out), "--recipe", "omni3d_paper", *tiny_overrides(p.channels, epochs=4)]


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="finds the workers' ranks in /proc")
def test_torchrun_restarts_a_lost_worker_from_the_last_checkpoint(small_pipeline, tmp_path):
    """2 gloo processes; rank 1 is SIGKILLed after the first epoch's checkpoint; torchrun --max-restarts 1
    starts both again, they resume by themselves, and the weights equal an uninterrupted run's, exactly."""
    p = small_pipeline
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    straight = tmp_path / "straight"
    run = subprocess.run(_torchrun(p, straight), capture_output=True, text=True, timeout=600, env=env)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]

    out = tmp_path / "restarted"
    agent = subprocess.Popen(_torchrun(p, out, "--max-restarts", "1"), stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True, env=env)
    state = out / "checkpoints" / "last.state.pt"
    deadline = time.time() + 600
    while time.time() < deadline and agent.poll() is None and not state.exists():
        time.sleep(0.01)
    epochs_done = len(read_results(out / "results.csv"))
    killed = _workers(agent.pid).get(1)
    assert killed is not None and agent.poll() is None, "the job ended before a worker could be lost"
    os.kill(killed, signal.SIGKILL)
    output, _ = agent.communicate(timeout=600)
    assert agent.returncode == 0, output[-3000:]
    assert epochs_done < 4, "killed after the last epoch"
    assert "torchrun restart 1 after a lost worker; resuming" in output, output[-3000:]

    for name in ("last.safetensors", "best.safetensors"):
        a, b = load_file(straight / "checkpoints" / name), load_file(out / "checkpoints" / name)
        assert a.keys() == b.keys()
        diff = max(float((a[k].double() - b[k].double()).abs().max()) for k in a)
        print(f"{name}: max |restarted - uninterrupted| = {diff}")
        assert diff == 0.0 and all(torch.equal(a[k], b[k]) for k in a)
    sa = torch.load(straight / "checkpoints" / "last.state.pt", weights_only=True)
    sb = torch.load(out / "checkpoints" / "last.state.pt", weights_only=True)
    assert all(torch.equal(sa["ema"][k], sb["ema"][k]) for k in sa["ema"])
    ra, rb = read_results(straight / "results.csv"), read_results(out / "results.csv")
    cols = [k for k in ra[0] if k.startswith(("loss", "val_", "lr"))]
    assert [[r[k] for k in cols] for r in ra] == [[r[k] for k in cols] for r in rb]
