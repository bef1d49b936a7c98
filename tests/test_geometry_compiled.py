"""The compiled kernels (geometry.kernels, numba) give the numpy paths' results: IoU3D overlap and
validity on random, degenerate, touching, nested and disjoint boxes, the reference cases, and the
Hungarian matchings against scipy, ties included."""

import os
import subprocess
import sys

import numba
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from scipy.spatial.transform import Rotation
from test_iou3d import OBJECTRON_TO_OMNI3D, cases, random_boxes

from moca3d_cli.geometry import box3d_overlap, box3d_validity, compiled, kernels, linear_assignment
from moca3d_cli.geometry.cuboid import TEMPLATE_SIGNS

UNIT = 0.5 * TEMPLATE_SIGNS


def both(monkeypatch, fn):
    """fn() on the numpy path, then on the compiled one (geometry.compiled's thresholds moved)."""
    out = []
    for threshold in (1 << 62, 0):
        monkeypatch.setattr(compiled, "COMPILED_MIN_ROWS", threshold)
        monkeypatch.setattr(compiled, "UNCACHED_MIN_ROWS", threshold)
        out.append(fn())
    return out


def pairs(rng):
    """(a, b) pairs of every kind: overlapping, identical, nested, float32 copies, touching at a face
    or a corner, sharing parts of faces, disjoint with overlapping bounds, far apart, thin, far from
    the origin, and invalid boxes on either side."""
    a, b = random_boxes(rng, 300), random_boxes(rng, 300)
    centre = a.mean(axis=1, keepdims=True)
    rot = Rotation.random(5, random_state=rng).as_matrix()
    shift = rng.normal(0, 2, (5, 1, 3))
    offsets = np.array([[1.0, 0, 0], [0.5, 0, 0], [1, 1, 1], [0.5, 0.5, 0], [0, 0, 0.999999]])
    turned = np.einsum("nij,kj->nki", rot, UNIT) + shift
    touching = np.einsum("nij,nkj->nki", rot, UNIT[None] + offsets[:, None]) + shift
    # a square turned 45° about z, 1 m along the diagonal: bounds overlap the unit box's, the boxes do not
    diamond = UNIT @ Rotation.from_rotvec([0, 0, np.pi / 4]).as_matrix().T + [1.0, 1.0, 0]
    invalid = np.repeat(UNIT[None] + 1.0, 5, axis=0)
    invalid[0, 6] += [0.2, 0.1, 0.3]                  # non-planar
    invalid[1, :, 2] = 1.0                            # flat
    invalid[2] = invalid[2, [0, 1, 3, 2, 4, 5, 7, 6]]  # bow-tie faces
    invalid[3, 3, 1] = np.nan
    invalid[4] = invalid[4, OBJECTRON_TO_OMNI3D]      # another dataset's order
    thin = UNIT * [1.0, 1e-4, 2.0]
    unit5 = np.repeat(UNIT[None] + 1.0, 5, axis=0)
    left = np.concatenate([a, a, a, a.astype(np.float32).astype(np.float64), turned, diamond[None], invalid,
                           unit5, thin[None], a[:20] * 3 + 1e4])
    right = np.concatenate([b, a, centre + 0.5 * (a - centre), a, touching, UNIT[None], unit5, invalid,
                            (thin + [0, 5e-5, 0])[None], b[:20] * 3 + 1e4])
    return left, right


def test_overlap_and_validity_match_the_numpy_path(monkeypatch):
    a, b = pairs(np.random.default_rng(7))
    (numpy_inter, numpy_iou), (inter, iou) = both(monkeypatch, lambda: box3d_overlap(a, b))
    assert np.isnan(numpy_iou).sum() == 10 and (numpy_iou == 0).sum() > 5
    # turned boxes touching at a face and at a corner (rows 1200, 1202): no volume, exactly, on both paths
    assert numpy_iou[[1200, 1202]].tolist() == iou[[1200, 1202]].tolist() == [0.0, 0.0]
    np.testing.assert_array_equal(np.isnan(iou), np.isnan(numpy_iou))
    np.testing.assert_allclose(iou, numpy_iou, rtol=0, atol=1e-12)
    np.testing.assert_allclose(inter, numpy_inter, rtol=1e-12, atol=1e-12)
    for boxes in (a, b):
        for tol in (None, 1.0):
            numpy_reason, reason = both(monkeypatch, lambda boxes=boxes, tol=tol: box3d_validity(
                boxes, right_angle_tol_deg=tol)[1])
            assert reason.tolist() == numpy_reason.tolist()
    assert set(box3d_validity(a)[1]) == {"", "non-planar face", "zero volume", "wrong vertex order", "non-finite"}


def test_reference_cases_on_the_compiled_path(monkeypatch, reference):
    monkeypatch.setattr(compiled, "COMPILED_MIN_ROWS", 0)
    monkeypatch.setattr(compiled, "UNCACHED_MIN_ROWS", 0)
    for case in cases(reference):
        a, b = np.array(case["box1"])[None], np.array(case["box2"])[None]
        if case["corner_order"].startswith("objectron"):
            a, b = a[:, OBJECTRON_TO_OMNI3D], b[:, OBJECTRON_TO_OMNI3D]
        inter, iou = box3d_overlap(a, b)
        assert iou[0] == pytest.approx(case["check_iou_independent"], abs=1e-5), case["name"]
        assert inter[0] == pytest.approx(case["check_intersection_volume"], rel=1e-5, abs=1e-9), case["name"]


def test_matchings_are_scipys_ties_included(monkeypatch):
    rng = np.random.default_rng(8)
    cost = np.concatenate([rng.normal(size=(300, 8, 8)), rng.integers(0, 3, (300, 8, 8)).astype(float),
                           np.ones((3, 8, 8)), np.where(rng.random((300, 8, 8)) < 0.3, np.inf, 1.0),
                           np.where(rng.random((100, 8, 8)) < 0.1, np.nan, rng.normal(size=(100, 8, 8)))])
    numpy_perm, perm = both(monkeypatch, lambda: linear_assignment(cost))
    finite = np.where(np.isfinite(cost), cost, 1e300)
    np.testing.assert_array_equal(numpy_perm, [linear_sum_assignment(c)[1] for c in finite])
    np.testing.assert_array_equal(perm, numpy_perm)


def test_small_batches_never_import_numba():
    script = ("import sys, numpy as np\n"
              "from moca3d_cli.geometry import box3d_iou, linear_assignment\n"
              "from moca3d_cli.geometry.cuboid import UNIT_CUBE\n"
              "boxes = np.repeat(UNIT_CUBE[None], 100, axis=0)\n"
              "assert (box3d_iou(boxes, boxes + 0.5) > 0).all()\n"
              "linear_assignment(np.random.default_rng(0).random((100, 8, 8)))\n"
              "assert 'numba' not in sys.modules\n")
    subprocess.run([sys.executable, "-c", script], check=True)


def test_kernels_compile_without_a_cache_where_none_is_writable(monkeypatch):
    # As on a read-only install with a read-only home: numba finds no cache folder for `cache=True`.
    monkeypatch.setattr(numba.core.config, "CACHE_LOCATOR_CLASSES", "UserProvidedCacheLocator")
    monkeypatch.setattr(numba.core.config, "CACHE_DIR", "")

    def twice(x):
        return 2.0 * x

    fn = kernels._jit(twice)
    assert fn(1.5) == 3.0 and fn.stats.cache_path is None


def test_without_a_cache_folder_mid_size_batches_stay_on_numpy_quietly():
    # A read-only install and home, as numba sees them: compiling anew in every process would cost more
    # than the kernels save on 10,000 rows, so nothing is compiled, and nothing is printed.
    script = ("import numpy as np\n"
              "from moca3d_cli.geometry import box3d_iou, compiled, kernels\n"
              "from moca3d_cli.geometry.cuboid import UNIT_CUBE\n"
              "boxes = np.repeat(UNIT_CUBE[None], 10000, axis=0)\n"
              "assert (box3d_iou(boxes, boxes + 0.5) > 0).all()\n"
              "assert not kernels.CACHED and not kernels.overlap_rows.signatures\n"
              "assert compiled.kernels(compiled.UNCACHED_MIN_ROWS) is kernels\n")
    env = {**os.environ, "NUMBA_CACHE_LOCATOR_CLASSES": "UserProvidedCacheLocator", "NUMBA_CACHE_DIR": ""}
    done = subprocess.run([sys.executable, "-W", "default", "-c", script], env=env, capture_output=True, text=True)
    assert (done.returncode, done.stdout, done.stderr) == (0, "", "")
