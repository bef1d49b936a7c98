from pathlib import Path

import pytest
import torch
from fixtures_pipeline import Pipeline, build_pipeline

ROOT = Path(__file__).resolve().parents[1]


FIXTURES = ROOT / "tests" / "fixtures"


@pytest.fixture(scope="session")
def reference() -> Path:
    """The reference implementation's numeric fixtures, kept in the repository (tests/fixtures/README.md)."""
    return FIXTURES


@pytest.fixture(autouse=True)
def not_quiet():
    """Every test starts with logs and tables on: `main(["--quiet", ...])` leaves the process quiet, and a
    test that reads what a stage printed must not depend on which test ran before it."""
    from moca3d_cli.console import set_quiet

    set_quiet(False)
    yield


@pytest.fixture(scope="module")
def one_thread():
    """Torch on one thread for a module of tiny-model tests: they are latency-bound, and on a busy
    machine a second OpenMP thread spins against other processes (~20x slower forwards)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def small_pipeline(tmp_path_factory) -> Pipeline:
    """A small real prepared + features pair, made once per test session (tests/fixtures_pipeline.py)."""
    return build_pipeline(tmp_path_factory.mktemp("pipeline"))
