"""Which batches run compiled (geometry/kernels.py, numba) and which in numpy.

Importing numba and loading the kernels' cached machine code costs ~0.7 s of CPU once per process;
the numpy paths cost ~80 µs an IoU3D pair, ~8 µs a box check and ~5 µs an 8×8 matching (scipy,
one call per instance), the compiled ones ~6, ~0.5 and ~2.5 µs. So a batch of at least
COMPILED_MIN_ROWS rows (boxes, pairs or matchings) is worth the kernels, and smaller ones —
predict, serve, small test sets — stay on numpy and never import numba. Both paths give the same
results to rounding (tests/test_geometry_compiled.py).
"""

from __future__ import annotations

COMPILED_MIN_ROWS = 8192


def kernels(n_rows: int):
    """geometry.kernels for a batch of n_rows rows, None where the numpy path is the cheaper."""
    if n_rows < COMPILED_MIN_ROWS:
        return None
    from . import kernels as compiled_kernels
    return compiled_kernels
