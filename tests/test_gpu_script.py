"""benchmarks/gpu.sh's CPU dry run: the whole script (data, cache-features, train, eval) on a tiny
backbone and model, with this interpreter instead of a new venv."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "benchmarks" / "gpu.sh"


def _run(*args: str, tmp_path: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "TMPDIR": str(tmp_path), "COLUMNS": "200"}
    return subprocess.run(["bash", str(SCRIPT), *args, "--python", sys.executable], capture_output=True, text=True,
                          timeout=600, env=env, cwd=ROOT)


def test_cpu_dry_run_prints_every_stage(tmp_path):
    run = _run("--device", "cpu", "--tiny", tmp_path=tmp_path)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-3000:]
    out = run.stdout
    for stage, unit in (("cache-features", "img/s"), ("train", "samples/s"), ("eval", "inst/s")):
        row = next((line for line in out.splitlines() if line.strip("│ ").startswith(stage)), None)
        assert row is not None, out
        rate = re.search(r"([0-9.]+) " + re.escape(unit), row)
        assert rate and float(rate.group(1)) > 0, row
    assert "loader alone" in out and "FAILED" not in out
    assert not list(tmp_path.glob("moca3d_gpu.*")), "the work folder is removed"


def test_a_missing_device_fails_fast():
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    run = subprocess.run(["bash", str(SCRIPT), "--device", "cuda", "--tiny", "--python", sys.executable],
                         capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert run.returncode != 0
    assert "CUDA is not available" in run.stderr and "Traceback" not in run.stderr
