"""PAG_uv / PAG_d / NHD / IoU3D against the reference's numbers, matching, rectification and pooling."""

import itertools
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from moca3d_cli.geometry import linear_assignment, project, rectify_cuboid
from moca3d_cli.geometry.cuboid import TEMPLATE_SIGNS, kabsch_cuboid
from moca3d_cli.metrics import METRICS, NHD_THRESHOLDS, at_most_key, instance_metrics, pooled, summarize


def metric_cases(reference):
    return json.loads((reference / "metric_cases.json").read_text())["metric_cases"]


def case_inputs(case):
    i = case["inputs"]
    lb = i["letterbox"]
    vs = i["virtual_scale_H_over_fy"]
    return dict(pred_uv_px512=np.array(i["pred_corner_coords_px512"])[None],
                pred_depth_m=np.array(i["pred_sampled_depths_virtual"])[None] / vs,
                gt_uv_px512=np.array(i["batch_gt_corners_normalized"])[None] * 512,
                gt_depth_m=np.array(i["batch_gt_depths_virtual"])[None] / vs,
                K=np.array(i["K"])[None],
                letterbox=np.array([[lb["scale"], lb["pad_left"], lb["pad_top"], 0.0]]),
                gt_bbox3d_cam=np.array(i["gt_bbox3D_cam_omni3d_order"])[None])


def test_reference_metric_cases(reference):
    cases = metric_cases(reference)
    assert len(cases) == 4
    for case in cases:
        e = case["expected"]
        m = instance_metrics(**case_inputs(case))
        close = dict(rel=1e-4, abs=1e-5)
        assert m["pag_uv_px512"][0] == pytest.approx(e["PAG_uv_px512"], **close), case["name"]
        assert m["pag_uv_naive_px512"][0] == pytest.approx(e["PAG_uv_naive_px512"], **close), case["name"]
        assert m["depth_abs_m"][0] == pytest.approx(e["PAG_d_m"], **close), case["name"]
        assert m["pag_d_pct"][0] == pytest.approx(100 * e["depth_diff_rate"], **close), case["name"]
        assert m["nhd"][0] == pytest.approx(e["NHD"], rel=1e-4, abs=1e-6), case["name"]
        assert m["nhd_sum"][0] == pytest.approx(8 * e["NHD"], rel=1e-4, abs=1e-5), case["name"]
        assert m["pag_uv_px"][0] == pytest.approx(e["PAG_uv_px512"] / case["inputs"]["letterbox"]["scale"], **close)
        # vertex for vertex, in the reference's order
        np.testing.assert_allclose(m["pred_cuboid_cam"][0], e["kabsch_rectified_pred_corners_3d"], atol=2e-5)


def test_reference_yaw_is_the_references_and_the_corrected_fit_is_better(reference):
    scaled = next(c for c in metric_cases(reference) if c["name"].startswith("uv_scaled"))
    inputs = case_inputs(scaled)
    ref = instance_metrics(**inputs)
    fixed = instance_metrics(**inputs, reference_yaw=False)
    assert fixed["iou3d"][0] > ref["iou3d"][0] + 0.05
    for key in ("pag_uv_px512", "nhd", "pag_d_pct"):
        assert fixed[key][0] == ref[key][0]


def test_linear_assignment_is_optimal():
    rng = np.random.default_rng(0)
    cost = rng.random((30, 6, 6))
    perm = linear_assignment(cost)
    best = np.array([min(sum(c[i, p[i]] for i in range(6)) for p in itertools.permutations(range(6))) for c in cost])
    got = np.take_along_axis(cost, perm[..., None], axis=2)[..., 0].sum(axis=1)
    np.testing.assert_allclose(got, best)
    assert (np.sort(perm, axis=1) == np.arange(6)).all()


def random_cuboids(rng, n):
    """Gravity-aligned boxes (yaw about camera y), as Omni3D's are, in front of the camera."""
    rot = Rotation.from_euler("y", rng.uniform(-np.pi, np.pi, (n, 1))).as_matrix()
    dims = rng.uniform(0.5, 3.0, (n, 3))
    centre = np.stack([rng.uniform(-3, 3, n), rng.uniform(-1, 1, n), rng.uniform(8, 30, n)], axis=1)
    return np.einsum("nij,nkj->nki", rot, 0.5 * TEMPLATE_SIGNS[None] * dims[:, None]) + centre[:, None]


def synthetic_instances(rng, n):
    """GT boxes seen by a KITTI-like camera, letterboxed from 1242x375."""
    box = random_cuboids(rng, n)
    K = np.repeat(np.array([[[721.5, 0, 609.6], [0, 721.5, 172.9], [0, 0, 1]]]), n, axis=0)
    scale, pad_left, pad_top = 512 / 1242, 0.0, 178.0
    uv_px512 = project(box, K) * scale + np.array([pad_left, pad_top])
    letterbox = np.repeat(np.array([[scale, pad_left, pad_top, 0.0]]), n, axis=0)
    return box, K, uv_px512, box[..., 2], letterbox


def test_perfect_predictions_score_zero_error_in_any_corner_order():
    rng = np.random.default_rng(1)
    box, K, uv, z, lb = synthetic_instances(rng, 40)
    shuffle = np.argsort(rng.random((40, 8)), axis=1)
    m = instance_metrics(np.take_along_axis(uv, shuffle[..., None], 1), np.take_along_axis(z, shuffle, 1),
                         uv, z, K, lb, box)
    for key in ("pag_uv_px512", "pag_uv_px", "pag_d_pct", "depth_abs_m", "nhd"):
        np.testing.assert_allclose(m[key], 0.0, atol=1e-6)
    assert (m["pag_uv_naive_px512"] > 0).all()
    assert m["iou3d_valid"].all()
    np.testing.assert_allclose(m["iou3d"], 1.0, atol=1e-4)     # the reference's 1e-6 in the Kabsch scales
    # the matching undoes the shuffle
    assert (np.take_along_axis(shuffle, m["match_uv"], 1) == np.arange(8)).all()


def test_errors_grow_with_noise_and_original_pixels_rescale():
    rng = np.random.default_rng(2)
    box, K, uv, z, lb = synthetic_instances(rng, 60)
    small = instance_metrics(uv + rng.normal(0, 1, uv.shape), z * 1.02, uv, z, K, lb, box)
    large = instance_metrics(uv + rng.normal(0, 6, uv.shape), z * 1.2, uv, z, K, lb, box)
    for key in ("pag_uv_px512", "nhd", "pag_d_pct", "depth_abs_m"):
        assert large[key].mean() > small[key].mean()
    assert large["iou3d"].mean() < small["iou3d"].mean()
    np.testing.assert_allclose(small["pag_uv_px"], small["pag_uv_px512"] * 1242 / 512)
    depth_only = instance_metrics(uv, z * 1.02, uv, z, K, lb, box)
    np.testing.assert_allclose(depth_only["pag_d_pct"], 2.0, rtol=1e-9)
    np.testing.assert_allclose(depth_only["depth_abs_m"], 0.02 * z.mean(axis=1), rtol=1e-9)


def test_exact_cuboid_is_recovered_by_the_corrected_rectification():
    rng = np.random.default_rng(3)
    box = random_cuboids(rng, 50)
    shuffled = box[:, rng.permutation(8)]
    fit = rectify_cuboid(shuffled, reference_yaw=False)
    d = np.linalg.norm(fit[:, :, None] - box[:, None], axis=-1).min(axis=2)
    assert d.max() < 1e-4
    # Kabsch of a box already in template order returns it
    np.testing.assert_allclose(kabsch_cuboid(box), box, atol=1e-4)


def test_invalid_prediction_scores_zero_iou_and_says_why():
    rng = np.random.default_rng(4)
    box, K, uv, z, lb = synthetic_instances(rng, 3)
    one_z = np.repeat(z.mean(axis=1, keepdims=True), 8, axis=1)      # all 8 corners at one point
    one_uv = np.repeat(uv.mean(axis=1, keepdims=True), 8, axis=1)
    m = instance_metrics(one_uv, one_z, uv, z, K, lb, box)
    assert (m["iou3d"] == 0).all() and not m["iou3d_valid"].any()
    assert all(r.startswith("prediction: ") for r in m["iou3d_invalid_reason"])


def test_pooling_is_instance_weighted():
    values = {k: np.array([1.0, 2.0, 3.0, 10.0]) for k in METRICS}
    values["nhd"] = np.array([0.04, 0.3, 0.6, 3.0])
    values["iou3d"] = np.array([0.0, 0.5, 0.7, 0.0])
    values["iou3d_valid"] = np.array([False, True, True, True])
    out = summarize(values, np.array(["KITTI", "KITTI", "KITTI", "SUNRGBD"]))
    assert set(out) == {"datasets", "total"} and set(out["datasets"]) == {"KITTI", "SUNRGBD"}
    total, kitti = out["total"], out["datasets"]["KITTI"]
    assert total["n"] == 4 and kitti["n"] == 3
    assert total["pag_uv_px512"] == pytest.approx(4.0)                 # not (2 + 10) / 2
    assert kitti["pag_uv_px512_median"] == pytest.approx(2.0)
    assert total[at_most_key("nhd", 0.05)] == 0.25 and total[at_most_key("nhd", 0.5)] == 0.5
    assert total[at_most_key("nhd", 2)] == 0.75
    assert total["iou3d_zero_frac"] == 0.5 and total["iou3d_invalid"] == 1
    assert total["nhd_max"] == 3.0
    for key in list(METRICS) + ["n"] + [at_most_key("nhd", t) for t in NHD_THRESHOLDS]:
        assert key in total
    assert pooled(values, np.array([False, False, False, True]))["pag_d_pct"] == 10.0


def test_non_finite_prediction_is_scored_not_raised():
    rng = np.random.default_rng(5)
    box, K, uv, z, lb = synthetic_instances(rng, 4)
    bad_uv = uv.copy()
    bad_uv[2, 3] = np.nan
    m = instance_metrics(bad_uv, z, uv, z, K, lb, box)
    assert np.isnan(m["pag_uv_px512"][2]) and np.isnan(m["nhd"][2])
    assert m["iou3d"][2] == 0 and m["iou3d_invalid_reason"][2] == "prediction: non-finite"
    np.testing.assert_allclose(np.delete(m["pag_uv_px512"], 2), 0.0, atol=1e-6)
    out = pooled(m)
    assert out["n"] == 4 and out["pag_uv_px512"] == pytest.approx(0.0, abs=1e-6)


def random_rotated_cuboids(rng, n):
    """Any rotation (pitch and roll too), in front of the camera."""
    rot = Rotation.random(n, random_state=rng).as_matrix()
    dims = rng.uniform(0.3, 3.0, (n, 3))
    centre = np.stack([rng.uniform(-3, 3, n), rng.uniform(-1, 1, n), rng.uniform(8, 30, n)], axis=1)
    return np.einsum("nij,nkj->nki", rot, 0.5 * TEMPLATE_SIGNS[None] * dims[:, None]) + centre[:, None]


def test_exact_cuboids_at_any_rotation_score_iou_one_as_boxes():
    rng = np.random.default_rng(6)
    box = random_rotated_cuboids(rng, 100)
    K = np.repeat(np.array([[[721.5, 0, 609.6], [0, 721.5, 172.9], [0, 0, 1]]]), 100, axis=0)
    lb = np.repeat(np.array([[512 / 1242, 0.0, 178.0, 0.0]]), 100, axis=0)
    uv = project(box, K) * lb[0, 0] + lb[0, 1:3]
    shuffled = np.stack([b[rng.permutation(8)] for b in box])
    m = instance_metrics(uv, box[..., 2], uv, box[..., 2], K, lb, box, pred_box_cam=shuffled)
    np.testing.assert_allclose(m["iou3d"], 1.0, atol=1e-6)
    assert m["iou3d_valid"].all()
    np.testing.assert_allclose(m["nhd"], 0.0, atol=1e-8)        # unproject(project(box)): round-off
    # the same corners as free points are rectified, and rectification is not exact off yaw-only boxes
    free = instance_metrics(uv, box[..., 2], uv, box[..., 2], K, lb, box)
    assert free["iou3d"].min() < 0.99


def test_a_box_that_is_not_a_cuboid_is_invalid_with_its_reason():
    rng = np.random.default_rng(7)
    box, K, uv, z, lb = synthetic_instances(rng, 3)
    pred = box.copy()
    pred[1, 4:, 0] += 0.3 * (box[1, 1, 0] - box[1, 0, 0])       # sheared: planar faces, oblique corners
    is_box = np.array([True, True, False])
    m = instance_metrics(uv, z, uv, z, K, lb, box, pred_box_cam=pred, is_box=is_box)
    assert m["iou3d_valid"].tolist() == [True, False, True]
    assert m["iou3d"][0] == pytest.approx(1.0, abs=1e-6) and m["iou3d"][1] == 0.0
    assert m["iou3d_invalid_reason"][1] == "prediction: not a cuboid"
    assert m["iou3d"][2] == pytest.approx(1.0, abs=1e-4)        # corner row: rectified


def test_absurd_and_non_finite_values_are_counted_not_hidden():
    rng = np.random.default_rng(8)
    box, K, uv, z, lb = synthetic_instances(rng, 20)
    bad_uv = uv.copy()
    bad_uv[3, 0] = 1e300                                      # the case: PAG_uv overflows to inf
    bad_z = z.copy()
    bad_z[5, 2] = 1e200                                       # finite, absurd depth
    m = instance_metrics(bad_uv, bad_z, uv, z, K, lb, box)
    out = pooled(m)
    assert out["n"] == 20
    assert out["n_invalid"]["pag_uv_px512"] == 1 and out["n_invalid"]["pag_uv_px"] == 1
    assert out["n_invalid"]["pag_d_pct"] == 1 and out["n_invalid"]["depth_abs_m"] == 1
    assert out["pag_uv_px512"] == pytest.approx(0.0, abs=1e-6)
    assert np.isfinite(out["pag_d_pct"]) and np.isfinite(out["nhd_max"])
    json.dumps(out, allow_nan=False)
    none_left = pooled({k: np.full(2, np.nan) if k != "iou3d_valid" else np.zeros(2, bool) for k in m})
    assert none_left["n_invalid"]["nhd"] == 2 and np.isnan(none_left["nhd"])


def test_px512_metrics_are_in_the_paper_frame_whatever_the_letterbox():
    # One scene scored in a 256 frame (coordinates and letterbox halved) gives the 512 frame's px512 numbers.
    rng = np.random.default_rng(4)
    n = 6
    box = rng.uniform(-1, 1, (n, 8, 3)) + np.array([0, 0, 8.0])
    K = np.tile(np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]]), (n, 1, 1))
    lb512 = np.tile([0.8, 0.0, 64.0, 0.0], (n, 1))
    uv = np.einsum("nij,nkj->nki", K, box)
    uv = uv[..., :2] / uv[..., 2:] * 0.8 + np.array([0.0, 64.0])
    z = box[..., 2]
    pred = uv + rng.normal(0, 5, uv.shape)
    m512 = instance_metrics(pred, z * 1.1, uv, z, K, lb512, box)
    lb256 = lb512 * np.array([0.5, 0.5, 0.5, 1.0])
    m256 = instance_metrics(pred / 2, z * 1.1, uv / 2, z, K, lb256, box, frame_px=256)
    for key in ("pag_uv_px512", "pag_uv_naive_px512", "pag_uv_px", "pag_d_pct", "nhd", "iou3d"):
        assert np.allclose(m256[key], m512[key]), key
    assert not np.allclose(instance_metrics(pred / 2, z, uv / 2, z, K, lb256, box)["pag_uv_px512"],
                           m512["pag_uv_px512"])
