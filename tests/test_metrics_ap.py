"""metrics_ap against pycocotools' COCOeval on the same detections: AP2D equals its bbox AP, AP3D
equals COCOeval with its IoU replaced by the exact 3D box IoU and its area ranges by Omni3D's depth
ranges; GT ignore flags and proximity evaluation as Omni3D's evaluator sets them."""

import contextlib
import io

import numpy as np
import pytest
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from moca3d_cli import metrics_ap
from moca3d_cli.geometry import box3d_iou


def _cuboid(centre, size, yaw):
    x, y, z = (np.array([[-1, 1, 1, -1, -1, 1, 1, -1], [-1, -1, 1, 1, -1, -1, 1, 1],
                         [-1, -1, -1, -1, 1, 1, 1, 1]]) * 0.5 * np.asarray(size)[:, None])
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * x + s * z, y, -s * x + c * z], axis=1) + centre


def scene(seed=0, n_images=12, n_cats=3):
    """GT boxes and detections near them (some good, some poor, duplicates, clutter), random scores."""
    rng = np.random.default_rng(seed)
    gt, det = [], []
    for img in range(1, n_images + 1):
        for _ in range(rng.integers(0, 5)):
            centre = rng.uniform([-4, -1, 3], [4, 1, 50])
            size, yaw = rng.uniform(0.5, 3, 3), rng.uniform(-np.pi, np.pi)
            box3d = _cuboid(centre, size, yaw)
            x1, y1 = rng.uniform(0, 500, 2)
            w, h = rng.uniform(5, 150, 2)
            cat = int(rng.integers(0, n_cats))
            gt.append((img, cat, [x1, y1, x1 + w, y1 + h], box3d, centre[2], bool(rng.random() < 0.15)))
            for _ in range(rng.integers(0, 4)):
                jitter = rng.normal(0, [0.3, 0.1, 1.0]) * rng.uniform(0, 1)
                b3 = _cuboid(centre + jitter, size * rng.uniform(0.7, 1.3, 3), yaw + rng.normal(0, 0.2))
                b2 = np.array([x1, y1, x1 + w, y1 + h]) + rng.normal(0, 0.05 * max(w, h), 4) * rng.uniform(0, 1)
                b2[2:] = np.maximum(b2[2:], b2[:2] + 1)
                c = cat if rng.random() < 0.85 else int(rng.integers(0, n_cats))
                det.append((img, c, b2.tolist(), b3, float(b3[:, 2].mean()), float(rng.random())))
        for _ in range(rng.integers(0, 3)):                       # clutter
            x1, y1 = rng.uniform(0, 500, 2)
            centre = rng.uniform([-4, -1, 3], [4, 1, 50])
            b3 = _cuboid(centre, rng.uniform(0.5, 3, 3), rng.uniform(-np.pi, np.pi))
            det.append((img, int(rng.integers(0, n_cats)), [x1, y1, x1 + 30, y1 + 40], b3, float(centre[2]),
                        float(rng.random())))
    return gt, det


def boxes(gt, det, mode):
    def side(rows, is_gt):
        area = np.array([(r[2][2] - r[2][0]) * (r[2][3] - r[2][1]) for r in rows], dtype=float)
        depth = np.array([r[4] for r in rows], dtype=float)
        return metrics_ap.Boxes(np.array([r[0] for r in rows], dtype=np.int64),
                                np.array([r[1] for r in rows], dtype=np.int64),
                                np.array([r[2] for r in rows], dtype=float).reshape(-1, 4),
                                np.array([r[3] for r in rows], dtype=float).reshape(-1, 8, 3),
                                area if mode == "2D" else depth,
                                score=None if is_gt else np.array([r[5] for r in rows], dtype=float),
                                ignore=np.array([r[5] for r in rows], dtype=bool) if is_gt else None)
    return side(gt, True), side(det, False)


class _Eval(COCOeval):
    """COCOeval with Omni3D's ignore flags (pycocotools sets `ignore` from iscrowd) and, in 3D, exact 3D IoU."""

    mode = "2D"

    def _prepare(self):
        super()._prepare()
        for g in self.cocoGt.anns.values():
            g["ignore"] = g["omni_ignore"]

    def computeIoU(self, imgId, catId):
        if self.mode == "2D":
            return super().computeIoU(imgId, catId)
        gt, dt = self._gts[imgId, catId], self._dts[imgId, catId]
        if not gt or not dt:
            return []
        dt = [dt[i] for i in np.argsort([-d["score"] for d in dt], kind="mergesort")][:self.params.maxDets[-1]]
        a = np.array([d["bbox3D"] for d in dt])
        b = np.array([g["bbox3D"] for g in gt])
        ia, ib = np.meshgrid(np.arange(len(a)), np.arange(len(b)), indexing="ij")
        return np.nan_to_num(box3d_iou(a[ia.ravel()], b[ib.ravel()]).reshape(len(a), len(b)))


def cocoeval(gt, det, mode, n_cats=3):
    def xywh(b):
        return [b[0], b[1], b[2] - b[0], b[3] - b[1]]
    images = sorted({r[0] for r in gt} | {r[0] for r in det})
    anns = [{"id": i + 1, "image_id": r[0], "category_id": r[1], "bbox": xywh(r[2]), "iscrowd": 0,
             "area": (r[2][2] - r[2][0]) * (r[2][3] - r[2][1]) if mode == "2D" else r[4],
             "bbox3D": r[3].tolist(), "omni_ignore": int(r[5])} for i, r in enumerate(gt)]
    coco = COCO()
    coco.dataset = {"images": [{"id": i} for i in images], "annotations": anns,
                    "categories": [{"id": c} for c in range(n_cats)]}
    with contextlib.redirect_stdout(io.StringIO()):
        coco.createIndex()
        dt = coco.loadRes([{"image_id": r[0], "category_id": r[1], "bbox": xywh(r[2]), "score": r[5],
                            "bbox3D": r[3].tolist()} for r in det])
        if mode == "3D":
            for d, r in zip(sorted(dt.anns.values(), key=lambda d: d["id"]), det, strict=True):
                d["area"] = r[4]
        ev = _Eval(coco, dt, "bbox")
        ev.mode = mode
        if mode == "3D":
            ev.params.iouThrs = metrics_ap.MODES["3D"]["thresholds"]
            ev.params.areaRng = [list(r) for r in metrics_ap.MODES["3D"]["ranges"]]
        ev.evaluate()
        ev.accumulate()
    return ev


@pytest.mark.parametrize("mode", ["2D", "3D"])
@pytest.mark.parametrize("seed", [0, 1])
def test_ap_equals_cocoeval(mode, seed):
    gt, det = scene(seed)
    g, d = boxes(gt, det, mode)
    m = metrics_ap.match(g, d, mode)
    categories = np.arange(3)
    ours = metrics_ap.accumulate(g, d, m, categories)
    ref = cocoeval(gt, det, mode).eval["precision"][..., 2]        # maxDets 100
    np.testing.assert_allclose(ours, ref, atol=1e-12)
    s = metrics_ap.summarize(ours, mode)
    assert 0.05 < s["AP"] < 0.95
    assert s["AP"] == pytest.approx(np.mean(ref[..., 0][ref[..., 0] > -1]))


def test_ap_small_batches_and_the_100_detection_cap():
    gt, det = scene(3)
    img, cat, box2d, box3d, depth, _ = gt[0]
    rng = np.random.default_rng(0)
    det = det + [(img, cat, box2d, box3d, depth, float(s)) for s in rng.uniform(0, 0.5, 120)]   # duplicates
    g, d = boxes(gt, det, "3D")
    m = metrics_ap.match(g, d, "3D", cells_per_batch=50)
    assert (~m.kept).sum() >= 20
    np.testing.assert_allclose(metrics_ap.accumulate(g, d, m, np.arange(3)),
                               cocoeval(gt, det, "3D").eval["precision"][..., 2], atol=1e-12)


def test_proximity_ignores_detections_far_from_every_gt():
    gt = [(1, 0, [0, 0, 100, 100], _cuboid([0, 0, 10], [1, 1, 1], 0), 10.0, False)]
    far = (1, 0, [300, 300, 350, 350], _cuboid([5, 0, 20], [1, 1, 1], 0), 20.0, 0.9)
    good = (1, 0, [0, 0, 100, 100], _cuboid([0, 0, 10], [1, 1, 1], 0), 10.0, 0.5)
    g, d = boxes(gt, [far, good], "3D")
    plain = metrics_ap.summarize(metrics_ap.accumulate(g, d, metrics_ap.match(g, d, "3D"), np.arange(1)), "3D")
    prox = metrics_ap.match(g, d, "3D", proximity_images=np.array([1]))
    near = metrics_ap.summarize(metrics_ap.accumulate(g, d, prox, np.arange(1)), "3D")
    assert prox.det_ignored[0, :, 0].all() and not prox.det_ignored[0, :, 1].any()
    assert near["AP"] == pytest.approx(1.0) and plain["AP"] < 0.6


def test_no_detections_score_zero_and_no_gt_is_undefined():
    gt, det = scene(5)
    g, d = boxes(gt, det[:0], "3D")
    none = metrics_ap.summarize(metrics_ap.accumulate(g, d, metrics_ap.match(g, d, "3D"), np.arange(3)), "3D")
    assert none["AP"] == 0.0                    # COCOeval: a category with GT and no detection has precision 0
    g, d = boxes(gt[:0], det, "2D")
    empty = metrics_ap.summarize(metrics_ap.accumulate(g, d, metrics_ap.match(g, d, "2D"), np.arange(3)), "2D")
    assert np.isnan(empty["AP"]) and all(np.isnan(v) for v in empty["per_category"])
