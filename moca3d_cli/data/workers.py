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

from ..artifacts.locks import pid_alive, process_start

POLL_SECONDS = 0.5


def exit_with(pid: int) -> None:
    """Start a daemon thread that ends this process as soon as process `pid` is gone (or already is)."""
    start = process_start(pid)

    def watch():
        while pid_alive(pid, start):
            time.sleep(POLL_SECONDS)
        os._exit(1)  # the run is gone: nothing of a worker's is worth flushing

    threading.Thread(target=watch, name=f"exit-with-{pid}", daemon=True).start()
