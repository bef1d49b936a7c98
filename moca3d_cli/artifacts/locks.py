"""Who is writing an `--out`: the lock beside it, process liveness, and the leftovers of dead runs.

While a stage writes `--out` it holds an exclusive lock on `<out>.lock` beside it (`out_lock`;
`manifest.publish` takes it), so a second run on the same `--out` stops at once, naming the first one's pid.
"""

from __future__ import annotations

import errno
import fcntl
import os
import re
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from ..errors import MocaError

LOCK_SUFFIX = ".lock"

_PROC = Path("/proc/self/stat").exists()


def process_start(pid: int) -> str | None:
    """The kernel's start time of `pid` (Linux /proc): None when it is gone or a zombie.

    The start time tells a reused pid from the process it was.
    """
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return None if fields[0] in ("Z", "X") else fields[19]


def pid_alive(pid: int, start: str | None = None) -> bool:
    """Whether process `pid` runs (with `start`, from `process_start`: and is still that process). The one
    liveness check: temp-file owners, locks and DataLoader workers' parents are all asked this way."""
    if _PROC:
        now = process_start(pid)
        return now is not None and (start is None or now == start)
    try:  # no /proc (macOS): signal 0 only tells whether the pid exists
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's live process
    return True


def remove_stale_temps(out: Path) -> list[Path]:
    """Remove `.NAME.tmp-PID` / `.NAME.old-PID` siblings of `out` (writers.temp_sibling's names) left by runs
    whose PID is dead."""
    out = Path(out)
    if not out.parent.is_dir():
        return []
    pattern = re.compile(rf"\.{re.escape(out.name)}\.(tmp|old)-(\d+)(\..*)?")
    removed = []
    for p in out.parent.iterdir():
        m = pattern.fullmatch(p.name)
        if m and int(m.group(2)) != os.getpid() and not pid_alive(int(m.group(2))):
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() and not p.is_symlink() else p.unlink(missing_ok=True)
            removed.append(p)
    return removed


_held_locks: dict[Path, int] = {}


def check_out_path(out: Path) -> None:
    """Refuse an `--out` that a stage cannot make its folder at: an existing file, or a symlink (publishing
    renames the folder into place, which would replace the link itself, not write where it points)."""
    out = Path(out)
    if out.is_symlink():
        raise MocaError(f"{out}: --out is a symbolic link (to {os.readlink(out)}); give the folder it points to "
                        f"or another --out")
    if out.exists() and not out.is_dir():
        raise MocaError(f"{out}: --out exists and is not a folder; choose another --out")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise MocaError(f"{out}: {parent} is not a folder; choose another --out")
            break


def _take_lock(out: Path, lock: Path) -> int:
    """The open, exclusively locked `lock` file, holding this pid; MocaError naming the holder when taken."""
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise MocaError(f"{out}: cannot write here ({exc.strerror or exc}: {exc.filename or lock}); "
                        f"choose another --out") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise
        raise MocaError(f"{out}: another moca3d run (pid {holder}) is writing it (lock {lock}); "
                        f"wait for it to finish or choose another --out") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


@contextmanager
def out_lock(out: Path) -> Iterator[Path]:
    """Hold an exclusive lock on `<out>.lock` (beside `out`: the folder itself may be renamed into place)
    for the block; a second holder fails at once with the first one's pid. Re-entrant within a process.
    Taken, it also removes the temporary folders of dead earlier runs on `out`."""
    out = Path(out)
    lock = out.with_name(out.name + LOCK_SUFFIX)
    key = lock.resolve()
    if key in _held_locks:
        yield lock
        return
    check_out_path(out)
    fd = _held_locks[key] = _take_lock(out, lock)
    try:
        remove_stale_temps(out)
        yield lock
    finally:
        del _held_locks[key]
        os.ftruncate(fd, 0)  # the file stays (removing it would race with a waiting run); the pid goes
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
