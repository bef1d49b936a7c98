import os
from pathlib import Path

import pytest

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
