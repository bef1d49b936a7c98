"""The package's writers: every file it writes goes through here, whole or not at all.

`atomic_path` / `atomic_write` write a temporary sibling, fsync it and rename it onto the file, so a
reader never sees half a file and a failed write leaves what was there before. On top of them:
`write_atomic` (text or bytes), `write_json`, `write_csv`. `json_text` is the one JSON encoder (floats
as Python's shortest round-trip text); `json_line` its one-line form for JSON-lines files, which a
resumable stage appends to through `open_append` (a line a kill cuts short is its reader's to drop).
"""

from __future__ import annotations

import csv
import errno
import io
import json
import os
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Callable, Iterable, Iterator, Sequence


def temp_sibling(path: Path, tag: str = "tmp") -> Path:
    # hidden and named after the pid, so a crashed writer's leftovers are recognisable (and removable:
    # locks.remove_stale_temps)
    return path.with_name(f".{path.name}.{tag}-{os.getpid()}")


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary sibling path for a writer that takes a file name (h5py, cv2, safetensors, savefig);
    on success it is fsynced and renamed onto `path`, on failure removed. Readers never see a half file."""
    path = Path(path)
    tmp = temp_sibling(path)
    try:
        yield tmp
        _fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextmanager
def atomic_write(path: Path, mode: str = "wb", **open_kwargs) -> Iterator[IO]:
    """`open(path, mode)` that replaces `path` only when the block succeeds (temporary sibling, fsync, rename)."""
    with atomic_path(path) as tmp, open(tmp, mode, **open_kwargs) as f:
        yield f


def write_atomic(path: Path, data: bytes | str) -> Path:
    """Replace `path` with `data` atomically (text is written as UTF-8, its newlines as they are)."""
    with atomic_write(path, "wb") as f:
        f.write(data.encode("utf-8") if isinstance(data, str) else data)
    return Path(path)


def json_text(data: Any, indent: int | None = 1, allow_nan: bool = True,
              default: Callable[[Any], Any] | None = None) -> str:
    """The one JSON encoder of what the package writes: ASCII, keys in their order, floats as the shortest
    text that reads back as the same number. `indent=None`: one line. `allow_nan=False` refuses NaN and
    infinity (a file documented as strict JSON); `default` turns what JSON lacks (a Path) into text."""
    return json.dumps(data, indent=indent, allow_nan=allow_nan, default=default)


def json_line(data: Any, allow_nan: bool = True) -> str:
    """One record of a JSON-lines file: `json_text` without spaces, ending in a newline."""
    return json.dumps(data, allow_nan=allow_nan, separators=(",", ":")) + "\n"


def canonical_json(obj: Any) -> str:
    """The text a content id hashes: sorted keys, no spaces, anything JSON lacks as its str."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def write_json(path: Path, data: Any, indent: int | None = 1, allow_nan: bool = True,
               default: Callable[[Any], Any] | None = None) -> Path:
    """`data` as `json_text` and a final newline, atomically."""
    return write_atomic(path, json_text(data, indent, allow_nan, default) + "\n")


def csv_text(columns: Sequence[str], rows: Iterable[Sequence[Any] | dict], line_end: str = "\r\n") -> str:
    """One CSV table: a header of `columns`, then each row (a sequence in column order or a dict keyed by
    column; missing dict keys are empty cells)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator=line_end)
    writer.writerow(columns)
    for row in rows:
        writer.writerow([row.get(c, "") for c in columns] if isinstance(row, dict) else row)
    return buf.getvalue()


def write_csv(path: Path, columns: Sequence[str], rows: Iterable[Sequence[Any] | dict]) -> Path:
    """`csv_text`, atomically (lines end in CRLF, as the csv module's default dialect writes them)."""
    return write_atomic(path, csv_text(columns, rows))


def open_append(path: Path, binary: bool = False) -> IO:
    """`path` opened to append records to (created when missing); the caller flushes after each record it
    wants kept."""
    return open(path, "ab") if binary else open(path, "a", encoding="utf-8")


# What a full or read-only disk, or a folder the user may not write, raises from any writer.
_FILESYSTEM_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG,
                      errno.ENOTDIR, errno.EISDIR, errno.EEXIST, errno.ENAMETOOLONG, errno.EIO, errno.EBUSY}


def filesystem_error(exc: BaseException) -> str | None:
    """One line for a filesystem fault (`<file>: <why>`), or None when `exc` is not one. The atomic writers
    have already removed their temporary files, so what was there before is what remains."""
    if not isinstance(exc, OSError) or exc.errno not in _FILESYSTEM_ERRNOS:
        return None
    name = exc.filename or "a file"
    advice = {errno.ENOSPC: "free some space and rerun (a long stage continues with --resume)",
              errno.EDQUOT: "free some space and rerun (a long stage continues with --resume)",
              errno.EROFS: "choose an --out on a writable disk"}.get(exc.errno, "check the path and its permissions")
    return f"{name}: cannot write ({exc.strerror or os.strerror(exc.errno)}); {advice}"
