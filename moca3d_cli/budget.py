"""What a `Predictor` may take of the machine: the head's working memory per box (which sets how many boxes go
through the head at once) and torch's threads within the cores other processes leave free."""

from __future__ import annotations

from . import devices
from .console import log


def head_box_bytes(mc) -> int:
    """An upper bound of the head's working memory per box: the padding mask at 512 (bool + two float
    copies) and about eight float maps of the last upsampling stage at heatmap size. It errs high, so a
    budget is never exceeded (benchmarks/predict.py measures the real growth per box)."""
    grid = mc.input_size // mc.patch_size
    maps = (grid << mc.upsample_stages) ** 2 * max(mc.d_model >> mc.upsample_stages, 16) if mc.head == "heatmap" \
        else grid ** 2 * mc.d_model
    return 4 * 8 * maps + 9 * mc.input_size ** 2


def within_free_cores(threads: int | None) -> int | None:
    """`threads` asked for, at most the cores other processes leave free: an OpenMP thread on a core another
    process holds stalls its whole team at every barrier, so
    a team larger than the free cores is slower than one thread (benchmarks/predict.py --threads-table). None
    stays None (the CLI's choice: the free cores)."""
    if threads is None or threads <= 1:
        return threads
    free = devices.free_cores()
    if threads > free:
        log(f"threads={threads}: {free} core(s) free (other processes hold the rest); using {free}")
        return free
    return threads
