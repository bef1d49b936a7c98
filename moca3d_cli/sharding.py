"""A long stage's work in shards: `--shard I/N` or a launcher's RANK/WORLD_SIZE, each shard's contiguous
slice, the marker a finished shard leaves, and the last one to finish merging.

`cache-features` and `boxfill` split their image tables this way; each names its files
`<name>-0000i-of-0000N.*` (plain `<name>.*` for a run of one shard).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Callable

from .artifacts.writers import write_json
from .console import log
from .errors import MocaError


def parse_shard(text: str | None) -> tuple[int, int] | None:
    """`I/N` (0 <= I < N) -> (I, N)."""
    if text is None:
        return None
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise MocaError(f"--shard '{text}': expected I/N, e.g. 0/4") from None
    if n < 1 or not 0 <= i < n:
        raise MocaError(f"--shard '{text}': need 0 <= I < N")
    return i, n


def launcher_shard() -> tuple[int, int] | None:
    """torchrun (or any launcher setting RANK/WORLD_SIZE): one shard per process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return (int(os.environ.get("RANK", "0")), world) if world > 1 else None


def shard_rows(num_rows: int, index: int, count: int) -> tuple[int, int]:
    """The contiguous slice [start, stop) of the work table that shard `index` of `count` owns."""
    return num_rows * index // count, num_rows * (index + 1) // count


def shard_stem(name: str, index: int, count: int) -> str:
    return name if count == 1 else f"{name}-{index:05d}-of-{count:05d}"


def write_shard_manifest(directory: Path, stem: str, info: dict) -> None:
    write_json(Path(directory) / f"{stem}.json", info)


def shard_manifests(directory: Path, name: str) -> dict[int, dict]:
    """{index: shard manifest} for the complete shards of `name` in `directory` (all of one shard count):
    the `<name>-0000i-of-0000N.json` markers."""
    pattern = re.compile(rf"^{re.escape(name)}-(\d{{5}})-of-(\d{{5}})\.json$")
    found: dict[int, dict] = {}
    counts = set()
    for p in Path(directory).iterdir():
        m = pattern.match(p.name)
        if m:
            found[int(m.group(1))] = json.loads(p.read_text())
            counts.add(int(m.group(2)))
    if len(counts) > 1:
        raise MocaError(f"{directory}: shards of different counts ({sorted(counts)}) in one directory")
    return found


def last_shard_merges(out: Path, count: int, done: dict, lock: Path, merge: Callable[[], dict]) -> dict:
    """Called by each shard as it finishes (`done`: the complete shards): the last one runs `merge`; an
    O_EXCL `lock` file keeps two that finish together from both merging."""
    if len(done) < count:
        log(f"{len(done)}/{count} shards complete; the last one to finish merges (or run --merge)")
        return {"shards_complete": len(done), "shards": count}
    try:
        os.close(os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
    except FileExistsError:
        log(f"{out}: another process is merging the shards (if none is, run --merge)")
        return {"shards_complete": len(done), "shards": count}
    try:
        return merge()
    finally:
        lock.unlink(missing_ok=True)
