"""Cuboid rectification of 8 free 3D corners, as the reference's IoU3D evaluation does it.

The network predicts 8 independent (u, v, depth) corners; unprojected they are 8 points that are
only roughly a box, in MoCA3D's canonical 2D order. Before a box IoU they are turned into a true
cuboid in Omni3D / pytorch3d vertex order:

1. order inference: a reference cuboid is fitted by PCA (`pca_cuboid`), and a Hungarian matching
   on 3D distance assigns each of the 8 points to one of its vertices (`infer_vertex_order`);
2. Kabsch/Procrustes onto the unit-cube template with a per-axis least-squares scale
   (`kabsch_cuboid`), which gives the rectified box in template (= Omni3D) vertex order;
3. its pose: centre, dimensions and rotation (`cuboid_pose`).

All functions are batched over a leading axis N and work in float64.
"""

from __future__ import annotations

import numpy as np

from .compiled import kernels as compiled_kernels

# Signs of the unit-cube template in Omni3D / pytorch3d vertex order: v0..v3 the z = -1/2 face
# (-x-y, +x-y, +x+y, -x+y), v4..v7 the same at z = +1/2.
TEMPLATE_SIGNS = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                           [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], dtype=np.float64)
UNIT_CUBE = 0.5 * TEMPLATE_SIGNS


def linear_assignment(cost: np.ndarray) -> np.ndarray:
    """Minimum-cost perfect matching per instance: cost (N, n, n) -> perm (N, n), row i ↔ column perm[i].

    scipy's Hungarian solver per instance, which keeps the reference's choice among tied optima;
    large batches run the same algorithm compiled (geometry.kernels, the same choices, tested
    against scipy). Non-finite costs (a NaN prediction) count as huge, so such an instance still
    gets a permutation.
    """
    cost = np.ascontiguousarray(cost, dtype=np.float64)
    if not np.isfinite(cost).all():
        cost = np.where(np.isfinite(cost), cost, 1e300)
    perm = np.empty(cost.shape[:2], dtype=np.int64)
    kernels = compiled_kernels(cost.shape[0])
    if kernels is not None:
        kernels.linear_assignment(cost, perm)
        return perm
    # Imported here: scipy.optimize is slow to import, and prepare imports geometry without matching.
    from scipy.optimize import linear_sum_assignment

    for i in range(cost.shape[0]):
        perm[i] = linear_sum_assignment(cost[i])[1]
    return perm


def pairwise_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, n, d), (N, m, d) -> (N, n, m) Euclidean distances.

    Summed one coordinate at a time, in place: the same sums in the same order as
    np.linalg.norm of the (N, n, m, d) differences, without building that array.
    """
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    total = np.zeros((a.shape[0], a.shape[1], b.shape[1]))
    for c in range(a.shape[-1]):
        diff = a[:, :, None, c] - b[:, None, :, c]
        total += np.multiply(diff, diff, out=diff)
    return np.sqrt(total, out=total)


def _normalize(v: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), eps)


def pca_cuboid(points: np.ndarray, reference_yaw: bool = True) -> np.ndarray:
    """(N, 8, 3) camera-frame points -> (N, 8, 3) reference cuboid in template vertex order.

    Up = mean of the 4 highest points (smallest camera y) minus mean of the 4 lowest; the ground-plane
    extents come from a PCA of the points projected on the plane ⟂ up; centre = mean of the points.

    `reference_yaw=True` reproduces the reference, which takes the box axes from the rows of the
    PCA rotation instead of its columns: the yaw is mirrored (θ -> -θ), so for a rotated box the
    reference cuboid is misaligned and the vertex matching that follows can come out mirrored,
    which then spoils the Kabsch fit. False uses the principal axes themselves.
    """
    p = np.asarray(points, dtype=np.float64)
    by_y = np.argsort(-p[..., 1], axis=-1, kind="stable")          # largest y (lowest on screen) first
    sorted_p = np.take_along_axis(p, by_y[..., None], axis=1)
    up = sorted_p[:, 4:].mean(axis=1) - sorted_p[:, :4].mean(axis=1)
    height = np.maximum(np.linalg.norm(up, axis=-1), 1e-6)
    up = up / height[:, None]
    centre = p.mean(axis=1)

    # The helper axis must not be parallel to up.
    ref = np.where((np.abs(up[:, 0]) > 0.99)[:, None], np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]))
    basis_x = _normalize(np.cross(up, ref))
    basis_z = np.cross(basis_x, up)
    q = p - centre[:, None]
    coords = np.stack([np.einsum("nkd,nd->nk", q, basis_x), np.einsum("nkd,nd->nk", q, basis_z)], axis=-1)
    cov = np.einsum("nki,nkj->nij", coords, coords) / 8.0
    u = np.linalg.svd(cov)[0]
    u[:, :, 1] *= np.where(np.linalg.det(u) < 0, -1.0, 1.0)[:, None]
    proj = np.einsum("nki,nij->nkj", coords, u)
    extents = proj.max(axis=1) - proj.min(axis=1)                  # (N, 2): length, width

    axes = np.swapaxes(u, 1, 2) if reference_yaw else u
    axis0 = axes[:, 0, 0, None] * basis_x + axes[:, 1, 0, None] * basis_z
    axis1 = axes[:, 0, 1, None] * basis_x + axes[:, 1, 1, None] * basis_z
    rot = np.stack([axis0, -up, -axis1], axis=-1)                  # columns: local x, y, z in camera frame
    rot[:, :, 2] *= np.where(np.linalg.det(rot) < 0, -1.0, 1.0)[:, None]
    half = 0.5 * np.stack([extents[:, 0], height, extents[:, 1]], axis=-1)
    local = TEMPLATE_SIGNS[None] * half[:, None, :]
    return np.einsum("nkj,nij->nki", local, rot) + centre[:, None]


def infer_vertex_order(points: np.ndarray, reference_yaw: bool = True) -> np.ndarray:
    """(N, 8, 3) points in any order -> (N, 8) permutation putting them in template vertex order.

    `points[n, order[n]]` lists, for each vertex of the PCA reference cuboid, the point matched to it.
    """
    reference = pca_cuboid(points, reference_yaw)
    return linear_assignment(pairwise_distances(reference, points))


def kabsch_cuboid(points: np.ndarray) -> np.ndarray:
    """(N, 8, 3) points in template vertex order -> (N, 8, 3) the least-squares cuboid through them.

    Rotation by Kabsch onto the centred unit cube (proper rotation enforced), then per local axis
    the least-squares scale |Σ y_k x_k| / (Σ y_k² + 1e-6) (at least 1e-6); uniform weights.
    """
    p = np.asarray(points, dtype=np.float64)
    w = 1.0 / (8.0 + 1e-6)                          # the reference's normalised weights, eps included
    mean = w * p.sum(axis=1, keepdims=True)
    x = p - mean
    y = UNIT_CUBE - w * UNIT_CUBE.sum(axis=0)
    h = w * np.einsum("ki,nkj->nij", y, x)
    u, _, vh = np.linalg.svd(h)
    flip = np.linalg.det(np.einsum("nij,njk->nik", u, vh)) < 0
    u[:, :, 2] *= np.where(flip, -1.0, 1.0)[:, None]
    rot = np.einsum("nij,njk->nik", u, vh)                          # maps local (row vectors) to camera
    x_local = np.einsum("nkj,nij->nki", x, rot)                     # x · Rᵀ
    scale = np.abs(w * np.einsum("ki,nki->ni", y, x_local) / (w * (y ** 2).sum(axis=0) + 1e-6))
    scale = np.maximum(scale, 1e-6)
    return np.einsum("nki,nij->nkj", y[None] * scale[:, None, :], rot) + mean


def rectify_cuboid(points: np.ndarray, reference_yaw: bool = True) -> np.ndarray:
    """(N, 8, 3) free corners in any order -> (N, 8, 3) rectified cuboid in Omni3D vertex order."""
    p = np.asarray(points, dtype=np.float64)
    order = infer_vertex_order(p, reference_yaw)
    return kabsch_cuboid(np.take_along_axis(p, order[..., None], axis=1))


def cuboid_pose(cuboid_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 8, 3) cuboids in Omni3D vertex order -> centre (N, 3), dimensions [w, h, l] (N, 3), R_cam (N, 3, 3).

    The inverse of Omni3D's box construction R·(±l/2, ±h/2, ±w/2) + centre: local x runs v0→v1
    (length l), y v0→v3 (height h), z v0→v4 (width w). R is the nearest rotation to the edge frame.
    """
    c = np.asarray(cuboid_cam, dtype=np.float64)
    axes = np.stack([c[:, 1] - c[:, 0], c[:, 3] - c[:, 0], c[:, 4] - c[:, 0]], axis=-1)   # columns x, y, z
    lengths = np.linalg.norm(axes, axis=1)
    u, _, vh = np.linalg.svd(axes / np.maximum(lengths[:, None, :], 1e-12))
    rot = u @ vh
    flip = np.linalg.det(rot) < 0          # a mirrored frame: keep x and y, turn z around
    rot[flip, :, 2] *= -1
    return c.mean(axis=1), lengths[:, [2, 1, 0]], rot
