"""Device choice: CUDA when available, else CPU; `--device` overrides. CPU threads: `configure_threads`.
Half precision on a CPU: `cpu_half_to_fp32`."""

from __future__ import annotations

import os
import sys
import time
from typing import TYPE_CHECKING

from .errors import MocaError

if TYPE_CHECKING:
    import torch


def resolve_device(name: str | None = None) -> torch.device:
    import torch

    if name in (None, "", "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(name)
    except RuntimeError:
        raise MocaError(f"--device '{name}': not a device (use cpu, cuda or cuda:N)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise MocaError(f"--device '{name}': CUDA is not available on this machine (use --device cpu)")
    return device


def _runnable_others() -> int:
    """Processes other than this one that are runnable right now (system-wide, from /proc/stat).

    Instantaneous, unlike the load average, which takes a minute to see a competitor that
    started with us; the median of three samples 2 ms apart ignores a momentary spike (every command
    pays this at start-up, so it stays a few milliseconds)."""
    counts = []
    for i in range(3):
        try:
            with open("/proc/stat") as f:
                line = next((ln for ln in f if ln.startswith("procs_running")), "procs_running 1")
        except OSError:
            return 0
        counts.append(int(line.split()[1]) - 1)  # minus this process, which is running while it reads
        if i < 2:
            time.sleep(0.002)
    return max(0, sorted(counts)[len(counts) // 2])


def free_cores() -> int:
    """Cores this process may use (its affinity mask) less those other runnable processes occupy, ≥ 1."""
    allowed = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, allowed - _runnable_others())


def auto_threads() -> int:
    """Intra-op threads for this process: one in a DataLoader worker (the main process owns the
    cores), the free cores shared among torchrun's local processes, else all free cores. An
    OpenMP thread that has to share its core with another busy process stalls every parallel
    region, which is why a busy core is not counted."""
    torch = sys.modules.get("torch")  # a DataLoader worker has torch loaded; prepare need not load it
    if torch is not None and torch.utils.data.get_worker_info() is not None:
        return 1
    local_procs = max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1") or 1))
    return max(1, free_cores() // local_procs)


def configure_threads(requested: int | None = None) -> int:
    """Set torch's intra-op thread count once per command: `requested` (`--threads N`), else the
    user's OMP_NUM_THREADS, else `auto_threads()`. Returns the count set.

    Through OMP_NUM_THREADS too, so that a command that has not imported torch (prepare without
    SAM2) does not import it for this, and torch picks the count up when it is loaded."""
    if requested is not None and requested < 1:
        raise MocaError(f"--threads {requested}: must be ≥ 1")
    env = os.environ.get("OMP_NUM_THREADS", "")
    threads = requested or (int(env) if env.isdigit() and int(env) > 0 else auto_threads())
    os.environ["OMP_NUM_THREADS"] = str(threads)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(threads)
    return threads


def cpu_half_to_fp32(precision: str, device_type: str, where: str) -> bool:
    """True (and one line said) when fp16 was asked for on a CPU, where it runs in fp32 instead.

    A CPU has no fast fp16 kernels: autocast to fp16 there runs many times slower than fp32 and needs
    a GradScaler for nothing. The reference recipe asks for fp16 (the reference trains on GPUs), so a
    laptop user of that recipe gets fp32 and is told; `auto` never picks fp16 on a CPU. bf16 is left
    as asked (CPUs with AMX/AVX512-BF16 run it fast)."""
    if precision != "fp16" or device_type != "cpu":
        return False
    from .console import log

    log(f"{where}=fp16 on a CPU is many times slower than fp32: running in fp32")
    return True
