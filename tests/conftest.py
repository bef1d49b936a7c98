import os
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def _reference_dir() -> Path:
    env = os.environ.get("MOCA3D_REFERENCE")
    return Path(env) if env else ROOT.parent / "shared" / "reference"


@pytest.fixture(scope="session")
def reference() -> Path:
    """The numeric fixtures in ../shared/reference (or $MOCA3D_REFERENCE)."""
    ref = _reference_dir()
    if not (ref / "README.md").is_file():
        pytest.fail(f"reference fixtures not found at {ref}; set MOCA3D_REFERENCE")
    return ref


@pytest.fixture(scope="module")
def one_thread():
    """Torch on one thread for a module of tiny-model tests: they are latency-bound, and on a busy
    machine a second OpenMP thread spins against other processes (~20x slower forwards)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
