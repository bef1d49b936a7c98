"""Exact oriented-box IoU: reference cases, an independent exact solver, Monte Carlo, properties, invalid boxes."""

import json

import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.spatial import ConvexHull, HalfspaceIntersection
from scipy.spatial.transform import Rotation

from moca3d_cli.geometry import (
    box2d_iou,
    box3d_iou,
    box3d_overlap,
    box3d_validity,
    box3d_vertex_order,
    box3d_volume,
    corner_angle_error_deg,
)
from moca3d_cli.geometry.cuboid import TEMPLATE_SIGNS

OBJECTRON_TO_OMNI3D = [0, 4, 6, 2, 1, 5, 7, 3]


def random_boxes(rng, n, spread=0.5):
    rot = Rotation.random(n, random_state=rng).as_matrix()
    dims = rng.uniform(0.3, 2.0, (n, 3))
    centre = rng.normal(0.0, spread, (n, 3))
    return np.einsum("nij,nkj->nki", rot, 0.5 * TEMPLATE_SIGNS[None] * dims[:, None]) + centre[:, None]


def cases(reference):
    return json.loads((reference / "iou3d_cases.json").read_text())


def test_reference_cases(reference):
    for case in cases(reference):
        a, b = np.array(case["box1"])[None], np.array(case["box2"])[None]
        if case["corner_order"].startswith("objectron"):
            assert not box3d_validity(a)[0][0] and box3d_validity(a)[1][0] == "wrong vertex order"
            assert np.isnan(box3d_iou(a, b)[0])
            a, b = a[:, OBJECTRON_TO_OMNI3D], b[:, OBJECTRON_TO_OMNI3D]
        tol = case["tol"] if not case["exact"] else min(case["tol"], 1e-6)
        inter, iou = box3d_overlap(a, b)
        assert iou[0] == pytest.approx(case["iou"], abs=tol), case["name"]
        assert box3d_iou(b, a)[0] == pytest.approx(case["iou"], abs=tol), case["name"]
        # the independent float64 solver's numbers are tighter than the pytorch3d-derived tolerances
        assert iou[0] == pytest.approx(case["check_iou_independent"], abs=1e-5), case["name"]
        assert inter[0] == pytest.approx(case["check_intersection_volume"], rel=1e-5, abs=1e-9), case["name"]


def _halfspaces(p):
    return ConvexHull(p).equations                     # n·x + c <= 0 inside


def exact_iou_scipy(a, b):
    """Independent: halfspace intersection of the two hulls (Chebyshev centre by LP), hull volume."""
    h = np.vstack([_halfspaces(a), _halfspaces(b)])
    norm = np.linalg.norm(h[:, :3], axis=1)
    res = linprog(np.array([0, 0, 0, -1.0]), A_ub=np.hstack([h[:, :3], norm[:, None]]), b_ub=-h[:, 3],
                  bounds=[(None, None)] * 3 + [(0, None)], method="highs")
    if res.status != 0 or res.x[3] <= 1e-9:
        return 0.0
    inter = ConvexHull(HalfspaceIntersection(h, res.x[:3]).intersections).volume
    return inter / (ConvexHull(a).volume + ConvexHull(b).volume - inter)


def test_matches_independent_exact_solver():
    rng = np.random.default_rng(1)
    a, b = random_boxes(rng, 60), random_boxes(rng, 60)
    expected = np.array([exact_iou_scipy(a[i], b[i]) for i in range(60)])
    got = box3d_iou(a, b)
    assert (expected > 0).sum() > 30
    np.testing.assert_allclose(got, expected, atol=1e-9)


def test_matches_monte_carlo():
    rng = np.random.default_rng(2)
    a, b = random_boxes(rng, 4, spread=0.3), random_boxes(rng, 4, spread=0.3)
    got = box3d_iou(a, b)
    for i in range(4):
        lo, hi = np.minimum(a[i].min(0), b[i].min(0)), np.maximum(a[i].max(0), b[i].max(0))
        pts = rng.uniform(lo, hi, (200_000, 3))
        ha, hb = _halfspaces(a[i]), _halfspaces(b[i])
        in_a = (pts @ ha[:, :3].T + ha[:, 3] <= 0).all(axis=1)
        in_b = (pts @ hb[:, :3].T + hb[:, 3] <= 0).all(axis=1)
        union = (in_a | in_b).sum()
        mc = (in_a & in_b).sum() / union
        sigma = np.sqrt(mc * (1 - mc) / union)
        assert abs(got[i] - mc) < 5 * sigma + 1e-3


def test_properties():
    rng = np.random.default_rng(3)
    a, b = random_boxes(rng, 200), random_boxes(rng, 200)
    iou = box3d_iou(a, b)
    np.testing.assert_allclose(iou, box3d_iou(b, a), atol=1e-12)
    np.testing.assert_allclose(box3d_iou(a, a), 1.0, atol=1e-9)
    assert ((iou >= 0) & (iou <= 1)).all()

    rot = Rotation.from_rotvec([0.4, -1.1, 2.0]).as_matrix()
    shift = np.array([120.0, -35.0, 60.0])
    moved_a, moved_b = a @ rot.T + shift, b @ rot.T + shift
    np.testing.assert_allclose(box3d_iou(moved_a, moved_b), iou, atol=1e-9)

    far = b + np.array([0.0, 100.0, 0.0])
    assert (box3d_iou(a, far) == 0).all()

    # nested: a box scaled about its own centre by 0.5 has IoU = 1/8
    centre = a.mean(axis=1, keepdims=True)
    inner = centre + 0.5 * (a - centre)
    np.testing.assert_allclose(box3d_iou(a, inner), 0.125, atol=1e-9)
    np.testing.assert_allclose(box3d_volume(inner), box3d_volume(a) / 8, rtol=1e-9)


def test_vertex_relabelling_of_a_box_keeps_its_iou():
    rng = np.random.default_rng(4)
    a, b = random_boxes(rng, 50), random_boxes(rng, 50)
    # a 180° turn about local y and a mirrored labelling describe the same solid
    for perm in ([5, 4, 7, 6, 1, 0, 3, 2], [1, 0, 3, 2, 5, 4, 7, 6]):
        np.testing.assert_allclose(box3d_iou(a[:, perm], b), box3d_iou(a, b), atol=1e-9)


def test_invalid_boxes_reported_not_raised():
    unit = 0.5 * TEMPLATE_SIGNS + 1.0
    nonplanar = unit.copy()
    nonplanar[6] += np.array([0.2, 0.1, 0.3])
    flat = unit.copy()
    flat[:, 2] = 1.0
    swapped = unit[[0, 1, 3, 2, 4, 5, 7, 6]]          # all faces planar, two are bow-ties
    nan_box = unit.copy()
    nan_box[3, 1] = np.nan
    boxes = np.stack([unit, nonplanar, flat, swapped, nan_box])
    valid, reason = box3d_validity(boxes)
    assert valid.tolist() == [True, False, False, False, False]
    assert reason.tolist() == ["", "non-planar face", "zero volume", "wrong vertex order", "non-finite"]
    iou = box3d_iou(boxes, np.repeat(unit[None], 5, axis=0))
    assert iou[0] == pytest.approx(1.0) and np.isnan(iou[1:]).all()
    assert np.isnan(box3d_volume(boxes)[1:]).all()


def test_nearly_coincident_faces_float32_ground_truth():
    """A perfect prediction against float32-stored GT: faces meet at angles of the order of the noise."""
    rng = np.random.default_rng(5)
    a = random_boxes(rng, 100) * 4.0 + np.array([0.0, 1.0, 20.0])
    for b in (a.astype(np.float32).astype(np.float64), a + rng.normal(0.0, 1e-6, a.shape)):
        expected = np.array([exact_iou_scipy(a[i], b[i]) for i in range(len(a))])
        np.testing.assert_allclose(box3d_iou(a, b), expected, atol=1e-5)
        assert box3d_iou(a, b).min() > 0.9999


def test_touching_boxes_and_shared_faces():
    unit = 0.5 * TEMPLATE_SIGNS
    touching = unit + np.array([1.0, 0.0, 0.0])
    half_overlap = unit + np.array([0.5, 0.0, 0.0])
    a = np.stack([unit, unit])
    b = np.stack([touching, half_overlap])
    np.testing.assert_allclose(box3d_iou(a, b), [0.0, 1 / 3], atol=1e-12)


def test_turned_boxes_touching_at_a_face_do_not_overlap():
    # Clipping leaves such a pair to the rounding of two opposite faces' contributions: 782 of these
    # 2000 pairs scored up to IoU 1/11 before the touching-face rule.
    rng = np.random.default_rng(12)
    rot = Rotation.random(2000, random_state=rng).as_matrix()
    shift = rng.normal(0.0, 3.0, (2000, 1, 3))
    unit = 0.5 * TEMPLATE_SIGNS
    a = np.einsum("nij,kj->nki", rot, unit) + shift
    for offset in ([1.0, 0, 0], [0, -1.0, 0], [1.0, 1.0, 1.0], [1.0, 0.3, 0]):
        assert (box3d_iou(a, np.einsum("nij,kj->nki", rot, unit + offset) + shift) == 0).all(), offset


def test_partly_shared_faces_match_the_exact_solver():
    unit = 0.5 * TEMPLATE_SIGNS
    others = [unit * [2, 1, 1], unit * [2, 1, 1] + [0.5, 0, 0], unit + [0.5, 0.5, 0], unit * [0.5, 1, 1] + [0.25, 0, 0],
              unit + [1, 1, 0], unit * [1, 1, 3]]
    rot = Rotation.from_rotvec([0.3, 0.5, -0.7]).as_matrix()
    a = np.repeat((unit @ rot.T)[None], len(others), axis=0) + [3.0, 1.0, 7.0]
    b = np.array([o @ rot.T for o in others]) + [3.0, 1.0, 7.0]
    np.testing.assert_allclose(box3d_iou(a, b), [0.5, 0.5, 1 / 7, 0.5, 0.0, 1 / 3], atol=1e-12)
    np.testing.assert_allclose(box3d_iou(a, b), [exact_iou_scipy(a[i], b[i]) for i in range(len(a))], atol=1e-12)


def test_shape_is_checked():
    with pytest.raises(ValueError, match=r"\(N, 8, 3\)"):
        box3d_iou(np.zeros((2, 8, 3)), np.zeros((3, 8, 3)))


def test_cuboid_vertex_order_is_recovered_from_any_labelling():
    rng = np.random.default_rng(11)
    a = random_boxes(rng, 200)
    shuffled = np.stack([box[rng.permutation(8)] for box in a])
    order, found = box3d_vertex_order(shuffled)
    assert found.all()
    ordered = np.take_along_axis(shuffled, order[..., None], axis=1)
    assert box3d_validity(ordered, right_angle_tol_deg=1e-6)[0].all()
    np.testing.assert_allclose(box3d_iou(ordered, a), 1.0, atol=1e-9)


def test_right_angles_are_checked_only_when_asked():
    unit = 0.5 * TEMPLATE_SIGNS + 1.0
    sheared = unit.copy()
    sheared[4:, 0] += 0.1                      # planar faces, a parallelepiped: corners at about 84°
    boxes = np.stack([unit, sheared])
    assert box3d_validity(boxes)[0].tolist() == [True, True]
    valid, reason = box3d_validity(boxes, right_angle_tol_deg=1.0)
    assert valid.tolist() == [True, False] and reason[1] == "not a cuboid"
    np.testing.assert_allclose(corner_angle_error_deg(boxes), [0.0, np.degrees(np.arctan(0.1))], atol=1e-9)
    assert box3d_validity(boxes, right_angle_tol_deg=6.0)[0].tolist() == [True, True]


def test_box2d_iou():
    a = np.array([[0, 0, 10, 10], [0, 0, 10, 10], [5, 5, 5, 9], [0, 0, np.nan, 1]], dtype=float)
    b = np.array([[0, 0, 10, 10], [5, 0, 15, 10], [20, 20, 30, 30]], dtype=float)
    iou = box2d_iou(a, b)
    assert iou.shape == (4, 3)
    np.testing.assert_allclose(iou[0], [1.0, 50 / 150, 0.0])
    np.testing.assert_allclose(iou[2:], 0.0)              # no area or NaN: never matched
