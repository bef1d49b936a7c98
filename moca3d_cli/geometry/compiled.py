"""Which batches run compiled (geometry/kernels.py, numba) and which in numpy.

Importing numba and loading the kernels' cached machine code costs ~0.7 s of CPU once per process;
the numpy paths cost ~80 µs an IoU3D pair, ~8 µs a box check and ~5 µs an 8×8 matching (scipy,
one call per instance), the compiled ones ~6, ~0.5 and ~2.5 µs. So a batch of at least
COMPILED_MIN_ROWS rows (boxes, pairs or matchings) is worth the kernels, and smaller ones —
predict, serve, small test sets — stay on numpy and never import numba. Both paths give the same
results to rounding (tests/test_geometry_compiled.py).

Where numba has no writable cache folder (a read-only install and home), every process compiles the
three kernels anew: ~9 s of CPU (a 2-core machine under load), against the ~90 µs an instance the
kernels save (an IoU3D pair, two box checks, two matchings). There only batches of at least
UNCACHED_MIN_ROWS rows run compiled; the question costs numba's import, not the compile (numba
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
