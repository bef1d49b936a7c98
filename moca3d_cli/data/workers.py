"""DataLoader workers that exit when the process that started them dies, even by SIGKILL.

Under the forkserver start method a worker's parent is the forkserver, not the run: torch's own
watchdog (`os.getppid()` changing) never fires, the workers hold the forkserver's "alive" pipe so it
never sees its clients go, and the resource tracker waits for them all. Left alone, a killed run
leaves the forkserver, its workers and the tracker behind indefinitely. So each worker watches the
run's pid itself and leaves when it is gone.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

POLL_SECONDS = 0.5
_PROC = Path("/proc/self/stat").exists()


def process_start(pid: int) -> str | None:
    """The kernel's start time of `pid` (Linux /proc): None when it is gone or a zombie.

    The start time tells a reused pid from the process we watch.
    """
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return None if fields[0] in ("Z", "X") else fields[19]


def _alive(pid: int, start: str | None) -> bool:
    if _PROC:
        return start is not None and process_start(pid) == start
    try:  # no /proc (macOS): signal 0 only tells whether the pid exists
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def exit_with(pid: int) -> None:
    """Start a daemon thread that ends this process as soon as process `pid` is gone (or already is)."""
    start = process_start(pid)

    def watch():
        while _alive(pid, start):
            time.sleep(POLL_SECONDS)
        os._exit(1)  # the run is gone: nothing of a worker's is worth flushing

    threading.Thread(target=watch, name=f"exit-with-{pid}", daemon=True).start()
