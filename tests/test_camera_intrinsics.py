"""geometry.camera.intrinsics_fault: what makes a 3x3 matrix a pinhole camera of an image (issue 32). A last row
[0, 0, 0] had given `valid: true` with null corners, [0, 0, -1] a mirrored projection, a 1e300 skew corners at
-1e298; each is now named."""

import numpy as np
import pytest

from moca3d_cli.errors import MocaError
from moca3d_cli.geometry.camera import intrinsics_fault
from moca3d_cli.inputs import check_K

GOOD = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]


def _with(i, j, value):
    K = np.array(GOOD)
    K[i, j] = value
    return K


@pytest.mark.parametrize("K, words", [
    (_with(2, 2, 0.0), "last row"), (_with(2, 2, -1.0), "last row"), (_with(2, 0, 0.5), "last row"),
    (_with(0, 1, 1e300), "skew"), (_with(0, 0, -500.0), "fx"), (_with(1, 1, 0.0), "fy"),
    (_with(1, 0, 3.0), "K[1][0]"), (_with(0, 2, np.inf), "finite"), (np.eye(2), "3x3"),
    (_with(0, 2, 1e9), "cx"),
])
def test_a_matrix_that_is_no_camera_is_named(K, words):
    fault = intrinsics_fault(K, 640, 480)
    assert fault is not None and words in fault, fault
    with pytest.raises(MocaError, match="^K: "):
        check_K(K, 640, 480)


def test_a_camera_passes_with_a_small_skew_and_rounding():
    assert intrinsics_fault(GOOD, 640, 480) is None
    assert intrinsics_fault(_with(0, 1, 2.5), 640, 480) is None
    assert intrinsics_fault(_with(2, 2, 1.0 + 1e-9), 640, 480) is None
    np.testing.assert_array_equal(check_K(GOOD, 640, 480), np.array(GOOD))
