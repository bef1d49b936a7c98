"""What made an artifact and what it was made from: checksums of files, the code's git revision, the
versions of the libraries and the GPU."""

from __future__ import annotations

import hashlib
import json
import os
import platform
import re
import subprocess
from pathlib import Path

from ..errors import MocaError
from .writers import atomic_write


def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def shipped_file(weights: Path, report: Path, missing: str) -> tuple[Path, dict]:
    """A file the package ships and its report, after checking the file's sha256 against the report's;
    `missing` says what the user can do when either is gone."""
    for path in (weights, report):
        if not path.is_file():
            raise MocaError(f"{path}: {missing}")
    info = json.loads(report.read_text())
    digest = sha256_file(weights)
    if digest != info.get("sha256"):
        raise MocaError(f"{weights}: sha256 {digest} is not the {info.get('sha256')} that {report.name} records "
                        f"(a changed file)")
    return weights, info


def checksum_cache_dir() -> Path:
    """Where checksums of large inputs are cached: `$XDG_CACHE_HOME/moca3d/sha256` (default ~/.cache), never
    beside the inputs themselves (users' dataset folders and Hub caches are not ours to write in)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "moca3d" / "sha256"


def cached_sha256(path: Path) -> str:
    """sha256 of a large file (a checkpoint), cached in the checksum cache keyed by its resolved path,
    device, inode, size and mtime (a file replaced or touched is hashed again)."""
    path = Path(path)
    real = os.path.realpath(path)
    st = os.stat(real)
    key = f"{real}\0{st.st_dev}:{st.st_ino}:{st.st_size}:{st.st_mtime_ns}"
    entry = checksum_cache_dir() / hashlib.sha256(real.encode(errors="surrogateescape")).hexdigest()
    try:
        stored_key, digest = entry.read_text(encoding="utf-8", errors="surrogateescape").rsplit("\n", 2)[:2]
        if stored_key == key and re.fullmatch(r"[0-9a-f]{64}", digest):
            return digest
    except (OSError, ValueError):
        pass
    digest = sha256_file(path)
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(entry, "w", encoding="utf-8", errors="surrogateescape") as f:
            f.write(f"{key}\n{digest}\n")
    except OSError:
        pass  # no writable cache folder: recompute next time
    return digest


def git_revision() -> str | None:
    """The commit of the code that runs (`-dirty` with uncommitted changes), or None outside a git checkout."""
    try:
        here = Path(__file__).resolve().parent
        out = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        if out.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None


def environment() -> dict:
    """Versions of what produced an artifact (read from package metadata: stages without torch never import it)."""
    import sys
    from importlib import metadata

    env = {"python": platform.python_version(), "platform": platform.platform()}
    for dist in ("torch", "numpy", "h5py", "transformers"):
        try:
            env[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    torch = sys.modules.get("torch")  # only a stage that already uses torch can have touched CUDA
    if torch is not None and torch.cuda.is_available():
        env["cuda"] = torch.version.cuda
        env["gpu"] = torch.cuda.get_device_name(0)
    return env
