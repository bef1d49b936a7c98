"""The HDF5 feature store: `features` (N, C, h, w) float16, one chunk per image, plus `file_path` and `valid`.

A store is written by one process per file. Shards (`features-0000i-of-0000N.h5`) are joined by
`features.h5`, a virtual dataset whose source paths are relative, so the directory can be moved.

Crash safety: an uncompressed store allocates every chunk when it is created, so writing features
only overwrites raw bytes in place and a kill can never leave the HDF5 metadata half-written.
Progress lives in a JSON sidecar that is replaced atomically after each block is flushed; rows it
does not list as done are recomputed on resume. A compressed store (lzf, gzip) allocates chunks as
they are written; it is flushed after every block, but HDF5 does not promise that a kill in the
middle of a write leaves its metadata intact — prefer the default for runs that may be killed.
"""

from __future__ import annotations

import errno
import os
import re
import shutil
from pathlib import Path

import h5py
import numpy as np

from ..artifacts.writers import atomic_path, write_json
from ..bounded import MAX_SMALL_BYTES, JSONError, loads_json, read_bytes, short
from ..console import log
from ..errors import MocaError
from ..sharding import shard_manifests

FEATURES_FILE = "features.h5"
FP16_MAX = float(np.finfo(np.float16).max)
STORE_NAME = "features"          # its shards: features-0000i-of-0000N.h5 (sharding.shard_stem)
# Attributes that must agree between a store and a run resuming or joining it.
COMPAT_ATTRS = ("backbone", "backbone_family", "checkpoint_sha256", "layer", "image_size", "grid", "mean", "std",
                "letterbox", "prepared_id", "compute_dtype", "num_images", "compression")
# What a store made before an attribute was recorded holds: every store before the family was named is DINOv3's.
LEGACY_ATTRS = {"backbone_family": "dinov3"}


def store_bytes(num_images: int, channels: int, grid: tuple[int, int]) -> int:
    return num_images * channels * grid[0] * grid[1] * 2


def _plain(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bytes):
        return value.decode()
    return value


def read_attrs(f: h5py.File) -> dict:
    return {**LEGACY_ATTRS, **{k: _plain(v) for k, v in f.attrs.items()}}


def check_compatible(path: Path, stored: dict, wanted: dict) -> None:
    stored = {**LEGACY_ATTRS, **stored}
    for key in COMPAT_ATTRS:
        if key in wanted and _plain(stored.get(key)) != _plain(wanted[key]):
            raise MocaError(f"{path}: attribute '{key}' is {stored.get(key)!r} but this run has {wanted[key]!r}; "
                            f"use the same backbone and settings, or another --out")


def to_float16(features: np.ndarray, names: list[str]) -> np.ndarray:
    """float16 copy; a non-finite value or one beyond the fp16 range is an error naming the image."""
    for feat, name in zip(features, names, strict=True):
        if not np.isfinite(feat).all():
            raise MocaError(f"{name}: the backbone produced non-finite features (NaN/inf); check the checkpoint "
                            f"or run with --dtype fp32")
        peak = float(np.abs(feat).max())
        if peak > FP16_MAX:
            raise MocaError(f"{name}: feature magnitude {peak:.4g} overflows float16 (max {FP16_MAX:.0f}); "
                            f"the checkpoint is not a normalised DINOv3")
    return features.astype(np.float16)


def progress_path(store: Path) -> Path:
    return Path(store).with_suffix(".progress.json")


def _load_progress(store: Path, num_rows: int) -> tuple[dict, str | None]:
    """The progress record of a store being filled, and why it was set aside (None when it was not)."""
    p = progress_path(store)
    fresh = {"next": 0, "failed": {}}
    if not p.exists():
        return fresh, None
    try:
        progress = loads_json(read_bytes(p, "progress record", MAX_SMALL_BYTES))
    except (MocaError, JSONError) as exc:
        return fresh, f"does not parse ({exc})"
    if not isinstance(progress, dict) or set(progress) != {"next", "failed"}:
        return fresh, "is not a progress record"
    nxt, failed = progress["next"], progress["failed"]
    if type(nxt) is not int or not 0 <= nxt <= num_rows:
        return fresh, f"has next {short(nxt)}, outside the store's {num_rows} rows"
    if not isinstance(failed, dict) or not all(re.fullmatch(r"\d{1,18}", k) and int(k) < nxt and isinstance(v, str)
                                               for k, v in failed.items()):
        return fresh, "lists failed rows that are not rows it attempted"
    return progress, None


def read_progress(store: Path, num_rows: int) -> dict:
    """{"next": rows before it were all attempted, "failed": {row: reason}} of a store being filled; a record
    that does not parse or does not fit the store counts for nothing (every row is computed again)."""
    return _load_progress(store, num_rows)[0]


def pending_rows(store: Path, num_rows: int) -> list[int]:
    """Rows still to compute: earlier failures first (retried), rows the record claims done that the store
    does not hold (`valid` unset), then everything from `next`. The record is checked, not trusted."""
    progress, problem = _load_progress(store, num_rows)
    if problem is not None:
        log(f"{progress_path(store)}: {problem}; computing every row of {Path(store).name} again")
    with h5py.File(store, "r") as f:
        valid = f["valid"][...] if "valid" in f else np.zeros(num_rows, dtype=bool)
    failed = {int(r) for r in progress["failed"]}
    unwritten = [r for r in np.flatnonzero(~valid[:progress["next"]]).tolist() if r not in failed]
    if unwritten:
        log(f"{progress_path(store)}: claims {len(unwritten)} rows done that {Path(store).name} does not hold; "
            f"computing them again")
    return sorted(failed | set(unwritten)) + list(range(progress["next"], num_rows))


def _reserve(tmp: Path, store: Path) -> None:
    """Reserve the disk blocks of a new uncompressed store (allocated, but sparse until written): a disk too
    small is then one line before any work, where a write failing mid-run leaves HDF5 unable to close the
    file (it crashes the process at exit)."""
    fd = os.open(tmp, os.O_RDWR)
    try:
        size = os.fstat(fd).st_size
        os.posix_fallocate(fd, 0, size)
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        free = shutil.disk_usage(tmp.parent).free
        raise MocaError(f"{store}: the store needs {size / 2**30:.3f} GiB, its disk has {free / 2**30:.3f} GiB free "
                        f"(No space left on device); free some space and rerun (a started run continues with "
                        f"--resume)") from None
    finally:
        os.close(fd)


class StoreWriter:
    """One store file being filled: rows are written in blocks, flushed, then recorded as done."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.progress_path = progress_path(self.path)
        self._file = h5py.File(self.path, "r+")
        self._features = self._file["features"]
        self._valid = self._file["valid"]
        self.num_rows = int(self._features.shape[0])
        self.progress = read_progress(self.path, self.num_rows)

    @classmethod
    def create(cls, path: Path, file_paths: list[str], channels: int, grid: tuple[int, int], attrs: dict,
               compression: str = "none") -> None:
        """Create the file complete (metadata final, all chunks allocated) under a temporary name, then rename."""
        path = Path(path)
        n = len(file_paths)
        dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
        dcpl.set_chunk((1, channels) + tuple(grid))
        if compression == "none":
            dcpl.set_alloc_time(h5py.h5d.ALLOC_TIME_EARLY)
            dcpl.set_fill_time(h5py.h5d.FILL_TIME_NEVER)
        elif compression == "lzf":
            dcpl.set_filter(h5py.h5z.FILTER_LZF, h5py.h5z.FLAG_OPTIONAL)
        elif compression == "gzip":
            dcpl.set_shuffle()
            dcpl.set_deflate(4)
        else:
            raise MocaError(f"compression '{compression}': use none, lzf or gzip")
        with atomic_path(path) as tmp:
            with h5py.File(tmp, "w") as f:
                f.create_dataset("features", shape=(n, channels) + tuple(grid), dtype=np.float16, dcpl=dcpl)
                f.create_dataset("file_path", data=np.asarray(file_paths, dtype=object),
                                 dtype=h5py.string_dtype("utf-8"))
                f.create_dataset("valid", data=np.zeros(n, dtype=bool))
                for k, v in attrs.items():
                    f.attrs[k] = v
            if compression == "none":
                _reserve(tmp, path)
        progress_path(path).unlink(missing_ok=True)

    def write(self, rows: list[int], features: np.ndarray) -> None:
        for r, feat in zip(rows, features, strict=True):
            self._features[r] = feat
            self._valid[r] = True

    def record(self, attempted: list[int], failed: dict[int, str]) -> None:
        """Flush the written rows, then mark `attempted` done (except `failed`) in the progress sidecar."""
        self._file.flush()
        fails = self.progress["failed"]
        for r in attempted:
            fails.pop(str(r), None)
        fails.update({str(r): msg for r, msg in failed.items()})
        tail = [r for r in attempted if r >= self.progress["next"]]
        if tail:
            self.progress["next"] = max(tail) + 1
        write_json(self.progress_path, self.progress)

    def close(self) -> None:
        if self._file.id.valid:
            self._file.close()


def merge_shards(directory: Path, count: int) -> dict:
    """Join complete shards into `features.h5` (virtual dataset, relative paths). Returns the merged attrs."""
    directory = Path(directory)
    shards = shard_manifests(directory, STORE_NAME)
    missing = [i for i in range(count) if i not in shards]
    if missing:
        listed = ", ".join(str(i) for i in missing[:10]) + (" ..." if len(missing) > 10 else "")
        raise MocaError(f"{directory}: shards {listed} of {count} are not complete; run them with --shard I/{count} "
                        f"(--resume continues a started one), then merge")
    first = shards[0]
    total = first["attrs"]["num_images"]
    expect = 0
    for i in range(count):
        s = shards[i]
        check_compatible(directory / s["file"], s["attrs"], first["attrs"])
        if s["rows"][0] != expect:
            raise MocaError(f"{directory / s['file']}: rows start at {s['rows'][0]}, expected {expect}")
        expect = s["rows"][1]
    if expect != total:
        raise MocaError(f"{directory}: shards cover {expect} of {total} images")
    channels, grid = first["channels"], tuple(first["attrs"]["grid"])
    layout = h5py.VirtualLayout(shape=(total, channels) + grid, dtype=np.float16)
    file_paths, valid = [], []
    for i in range(count):
        s = shards[i]
        start, stop = s["rows"]
        with h5py.File(directory / s["file"], "r") as f:
            file_paths.extend(f["file_path"].asstr()[...].tolist())
            valid.append(f["valid"][...])
        # Relative source name: resolved next to features.h5, so the directory can move.
        layout[start:stop] = h5py.VirtualSource(s["file"], "features", shape=(stop - start, channels) + grid)
    attrs = {**LEGACY_ATTRS, **{k: v for k, v in first["attrs"].items() if k not in ("row_start", "row_stop")}}
    attrs["num_shards"] = count
    out = directory / FEATURES_FILE
    with atomic_path(out) as tmp, h5py.File(tmp, "w") as f:
        f.create_virtual_dataset("features", layout, fillvalue=np.float16(np.nan))
        f.create_dataset("file_path", data=np.asarray(file_paths, dtype=object), dtype=h5py.string_dtype("utf-8"))
        f.create_dataset("valid", data=np.concatenate(valid))
        for k, v in attrs.items():
            f.attrs[k] = v
    return attrs


class FeatureReader:
    """Random access to a feature store; `reader[image_index] -> (C, h, w) float16`.

    The HDF5 file is opened lazily in the process that reads (re-opened after a fork), so the reader
    pickles and works in DataLoader workers under fork, spawn and forkserver.
    """

    def __init__(self, features_dir_or_h5: str | Path):
        path = Path(features_dir_or_h5)
        if path.is_dir():
            path = path / FEATURES_FILE
        if not path.is_file():
            raise MocaError(f"{path}: no feature store; run `moca3d cache-features` (or merge its shards)")
        self.path = path
        try:
            with self._open() as f:
                if "features" not in f or "file_path" not in f:
                    raise MocaError(f"{path}: not a moca3d feature store (datasets 'features', 'file_path' missing)")
                self.attrs = read_attrs(f)
                self.shape = tuple(f["features"].shape)
                self.file_paths = np.asarray(f["file_path"].asstr()[...], dtype=str)
                self.valid = f["valid"][...] if "valid" in f else np.ones(self.shape[0], dtype=bool)
        except OSError as exc:
            raise MocaError(f"{path}: cannot be opened as HDF5 ({exc})") from None
        self._file = None
        self._dataset = None
        self._pid = None

    def _open(self) -> h5py.File:
        # Default locking, so it never conflicts with other opens of the same file in this process
        # (HDF5 refuses mixed modes); on NFS/Lustre set HDF5_USE_FILE_LOCKING=FALSE for the whole process.
        return h5py.File(self.path, "r")

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, index: int) -> np.ndarray:
        if self._pid != os.getpid():
            self._file = self._open()
            self._dataset = self._file["features"]
            self._pid = os.getpid()
        return self._dataset[index]

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.update(_file=None, _dataset=None, _pid=None)
        return state

    def close(self) -> None:
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file = self._dataset = self._pid = None
