"""Which batches run compiled (geometry/kernels.py, numba) and which in numpy.

Importing numba and loading the kernels' cached machine code is paid once per process; the kernels
then save a little on every IoU3D pair, box check and 8×8 matching (numpy and scipy take one call per
instance). So a batch of at least COMPILED_MIN_ROWS rows (boxes, pairs or matchings) is worth the
kernels, and smaller ones — predict, serve, small test sets — stay on numpy and never import numba.
Both paths give the same results to rounding (tests/test_geometry_compiled.py); benchmarks/eval.py
times both and the one-off cost.

Where numba has no writable cache folder (a read-only install and home), every process compiles the
three kernels anew, which costs far more than loading them; there only batches of at least
UNCACHED_MIN_ROWS rows run compiled. The question costs numba's import, not the compile (numba
compiles at the first call).
"""

from __future__ import annotations

COMPILED_MIN_ROWS = 8192
UNCACHED_MIN_ROWS = 131072


def kernels(n_rows: int):
    """geometry.kernels for a batch of n_rows rows, None where the numpy path is the cheaper."""
    if n_rows < COMPILED_MIN_ROWS:
        return None
    from . import kernels as compiled_kernels
    if not compiled_kernels.CACHED and n_rows < UNCACHED_MIN_ROWS:
        return None
    return compiled_kernels
