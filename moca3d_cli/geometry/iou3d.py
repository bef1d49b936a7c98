"""Exact IoU of oriented 3D boxes (convex hexahedra with planar faces), batched in numpy.

Boxes are (N, 8, 3) corner arrays in Omni3D / pytorch3d vertex order (v0..v3 one face, v4..v7 the
opposite one, vi+4 opposite vi), the order `pytorch3d.ops.box3d_overlap` takes. Any convex
hexahedron with planar faces works, not only cuboids.

The intersection of two convex polyhedra is bounded by the faces of each clipped by the other's
half-spaces. Each face polygon is clipped (Sutherland–Hodgman, all pairs at once) against the 6
planes of the other box, and the volume follows from the divergence theorem,
V = Σ_faces (n·x₀)·area / 3.

Two details keep nearly coincident faces (a prediction that matches float32 ground truth) exact:
each face is first projected onto its own fitted plane, so that a face of A and a face of B that
meet at a tiny angle are cut along the same line, P_A ∩ P_B, from both sides (with vertices left
off-plane by float noise the two cuts disagree by noise / angle); and a face of B that lies in a
face plane of A with the same outward normal (within 1e-8 of the size) is dropped while that
face of A is not clipped by it, since A's face then covers the shared region once; and where a
face of B lies in a face plane of A facing the other way, the boxes meet in a face at most and
the volume is 0, exactly (clipping would leave it to the rounding of two opposite contributions).

Boxes that are not convex hexahedra in this vertex order are reported by `box3d_validity` and give
NaN, never an exception.

Large batches run the same computations compiled, one box or pair at a time (geometry.kernels, numba;
geometry.compiled says when), small ones in numpy, all boxes at once.
"""

from __future__ import annotations

import itertools

import numpy as np

from .compiled import kernels as compiled_kernels
from .corners import FACES

# Why a box is invalid, by the first check it fails ("" valid); geometry.kernels returns indices into it.
REASONS = ("", "non-finite", "zero volume", "degenerate face", "non-planar face", "wrong vertex order")

def _scale(corners: np.ndarray) -> np.ndarray:
    """Box size (N,): the largest vertex distance from the centroid, times 2 (≈ space diagonal)."""
    c = corners - corners.mean(axis=1, keepdims=True)
    return 2.0 * np.sqrt((c ** 2).sum(-1).max(axis=1))


def _face_planes(corners: np.ndarray):
    """Outward unit normals (N, 6, 3) and offsets (N, 6) with n·x = d on each face, plus face vertices.

    The normal is the cross product of the diagonals (exact for planar quads, a least-squares-like
    fit otherwise), oriented away from the box centroid whatever the winding.
    """
    q = corners[:, FACES]                                            # (N, 6, 4, 3)
    n = np.cross(q[:, :, 2] - q[:, :, 0], q[:, :, 3] - q[:, :, 1])
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-300)
    d = np.einsum("nfc,nfc->nf", n, q.mean(axis=2))
    inward = np.einsum("nfc,nc->nf", n, corners.mean(axis=1)) > d
    sign = np.where(inward, -1.0, 1.0)
    return n * sign[..., None], d * sign, q


def _quad_areas(q: np.ndarray, n: np.ndarray) -> np.ndarray:
    return 0.5 * np.abs(np.einsum("nfc,nfc->nf", np.cross(q[:, :, 2] - q[:, :, 0], q[:, :, 3] - q[:, :, 1]), n))


def box3d_validity(corners: np.ndarray, planar_rtol: float = 1e-4, min_area: float = 1e-8,
                   right_angle_tol_deg: float | None = None):
    """(N, 8, 3) -> (valid (N,) bool, reason (N,) str, '' when valid).

    Reasons, first that applies: non-finite; zero volume (volume ≤ 1e-9·size³); degenerate face (a
    triangle of a face with area ≤ 1e-9·size² or ≤ min_area, the reference's absolute floor in
    the corners' units squared, m²); non-planar face (a vertex farther than
    planar_rtol·size from its face plane — the reference uses an absolute 1e-4 m); wrong vertex
    order (a face is not a convex quad, or the other vertices are not all strictly on the inner
    side of each face plane — e.g. another dataset's corner order, whose "faces" are diagonals).
    size ≈ the space diagonal. Mirrored (left-handed) orders of a valid box are accepted.

    With `right_angle_tol_deg`, a box must also be a cuboid: at every vertex its three edges meet
    at 90° within that tolerance, else "not a cuboid" — planar faces with right angles at all
    corners make a cuboid, so a box another model predicts can be scored as it is.
    """
    x = np.ascontiguousarray(corners, dtype=np.float64)
    kernels = compiled_kernels(x.shape[0])
    if kernels is None:
        reason = _reasons(x, planar_rtol, min_area)
    else:
        reason = np.array(REASONS, dtype=object)[kernels.validity_codes(x, planar_rtol, min_area)]
    if right_angle_tol_deg is not None:
        reason[(reason == "") & (corner_angle_error_deg(x) > right_angle_tol_deg)] = "not a cuboid"
    return reason == "", reason.astype(str)


def _reasons(x: np.ndarray, planar_rtol: float, min_area: float) -> np.ndarray:
    """box3d_validity's reasons (N,) object, but "not a cuboid", on all boxes at once."""
    n_boxes = x.shape[0]
    reason = np.full(n_boxes, "", dtype=object)
    finite = np.isfinite(x).all(axis=(1, 2))
    reason[~finite] = REASONS[1]
    x = np.where(finite[:, None, None], x, 0.0)
    x = x - x.mean(axis=1, keepdims=True)
    size = np.maximum(_scale(x), 1e-300)
    n, d, q = _face_planes(x)
    volume = (d * _quad_areas(q, n)).sum(axis=1) / 3.0

    tri = np.concatenate([np.cross(q[:, :, 1] - q[:, :, 0], q[:, :, 2] - q[:, :, 0]),
                          np.cross(q[:, :, 2] - q[:, :, 0], q[:, :, 3] - q[:, :, 0])], axis=1)
    tri_area = 0.5 * np.linalg.norm(tri, axis=-1).min(axis=1)
    off_plane = np.abs(np.einsum("nfkc,nfc->nfk", q, n) - d[..., None]).max(axis=(1, 2))

    # Convex quad: every turn along the cycle has the same sense as the diagonal normal.
    edges = np.roll(q, -1, axis=2) - q
    turns = np.cross(edges, np.roll(edges, -1, axis=2))
    winding = np.cross(q[:, :, 2] - q[:, :, 0], q[:, :, 3] - q[:, :, 1])
    convex_quads = (np.einsum("nfkc,nfc->nfk", turns, winding) > 0).all(axis=(1, 2))
    # Supporting planes: the 4 vertices off each face lie strictly inside.
    off_face = np.ones((6, 8), dtype=bool)
    off_face[np.arange(6)[:, None], FACES] = False
    s = np.einsum("nkc,nfc->nfk", x, n) - d[..., None]
    supporting = ((s < -1e-6 * size[:, None, None]) | ~off_face[None]).all(axis=(1, 2))

    checks = [volume <= 1e-9 * size ** 3, tri_area <= np.maximum(1e-9 * size ** 2, min_area),
              off_plane > planar_rtol * size, ~(convex_quads & supporting)]
    for name, bad in zip(REASONS[2:], checks, strict=True):
        reason[(reason == "") & bad] = name
    return reason


# The 3 edge neighbours of each vertex in Omni3D vertex order.
_NEIGHBOURS = np.array([[1, 3, 4], [0, 2, 5], [1, 3, 6], [0, 2, 7], [5, 7, 0], [4, 6, 1], [5, 7, 2], [4, 6, 3]])


def corner_angle_error_deg(corners: np.ndarray) -> np.ndarray:
    """(N, 8, 3) in Omni3D vertex order -> (N,) the largest |angle − 90°| between two edges at a vertex."""
    x = np.asarray(corners, dtype=np.float64)
    edges = x[:, _NEIGHBOURS] - x[:, :, None]                                  # (N, 8, 3 edges, 3)
    edges = edges / np.maximum(np.linalg.norm(edges, axis=-1, keepdims=True), 1e-300)
    cos = np.stack([np.einsum("nvc,nvc->nv", edges[:, :, i], edges[:, :, j]) for i, j in ((0, 1), (0, 2), (1, 2))],
                   axis=-1)
    with np.errstate(invalid="ignore"):
        err = np.degrees(np.abs(np.arcsin(np.clip(cos, -1.0, 1.0))))           # |90° − arccos(cos)|
    return np.where(np.isfinite(err), err, 90.0).max(axis=(1, 2))


# Template signs as 0/1 per local axis: v1 = v0 + e_x, v2 = v0 + e_x + e_y, ... (cuboid.TEMPLATE_SIGNS).
_STEPS = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
_TRIPLES = np.array([t for t in itertools.combinations(range(1, 8), 3)])


def box3d_vertex_order(corners: np.ndarray, chunk: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """(N, 8, 3) corners of cuboids in any order -> (order (N, 8), found (N,) bool) with
    `corners[n, order[n]]` in Omni3D vertex order (possibly its mirror, which describes the same solid).

    Of the 7 vectors from the first point to the others, the cuboid's three edges are the only
    triple whose 0/1 sums land on all 8 points (nearest-neighbour tests fail on thin boxes, whose
    short face diagonals are shorter than the long edges), so all 35 triples are tried and the one
    whose sums miss the points least is kept; each vertex is then the point nearest its sum.
    `found` is False where those nearest points are not 8 different ones or are not finite; `order`
    is then the identity. Whether the result is a valid cuboid is for `box3d_validity` to say.
    """
    x = np.asarray(corners, dtype=np.float64)
    order = np.tile(np.arange(8), (x.shape[0], 1))
    for start in range(0, x.shape[0], chunk):
        c = x[start:start + chunk]
        vec = c[:, 1:] - c[:, :1]                                               # (n, 7, 3)
        edges = vec[:, _TRIPLES - 1]                                             # (n, 35, 3, 3)
        target = c[:, None, :1] + np.einsum("va,ntac->ntvc", _STEPS, edges)      # (n, 35, 8, 3)
        miss = np.linalg.norm(target[:, :, :, None] - c[:, None, None], axis=-1)  # (n, 35, 8 targets, 8 points)
        miss = np.where(np.isfinite(miss), miss, np.inf)
        best = np.argmin(miss.min(axis=3).sum(axis=2), axis=1)
        order[start:start + chunk] = np.argmin(miss[np.arange(c.shape[0]), best], axis=2)
    found = (np.sort(order, axis=1) == np.arange(8)).all(axis=1) & np.isfinite(x).all(axis=(1, 2))
    return np.where(found[:, None], order, np.arange(8)), found


def box3d_volume(corners: np.ndarray) -> np.ndarray:
    """(N, 8, 3) -> (N,) volumes; NaN for boxes `box3d_validity` rejects."""
    x = np.asarray(corners, dtype=np.float64)
    valid, _ = box3d_validity(x)
    x = np.where(valid[:, None, None], x, 0.0)
    x = x - x.mean(axis=1, keepdims=True)
    n, d, q = _face_planes(x)
    return np.where(valid, (d * _quad_areas(q, n)).sum(axis=1) / 3.0, np.nan)


def _dot(poly: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(M, W, 3) · (M, 3) -> (M, W); explicit, as einsum is slow for a length-3 contraction."""
    return poly[..., 0] * n[:, None, 0] + poly[..., 1] * n[:, None, 1] + poly[..., 2] * n[:, None, 2]


def _clip(poly: np.ndarray, count: np.ndarray, s: np.ndarray):
    """Clip closed convex polygons (M, W, 3) to the half-spaces s ≤ 0 (Sutherland–Hodgman), given
    each slot's signed distance s (M, W) to the plane.

    `poly[m, :count[m]]` are the vertices and `poly[m, count[m]]` repeats the first, so each edge is
    (slot i, slot i + 1) without a gather. Returns the clipped polygons in the same form and their
    counts.
    """
    m, w = poly.shape[0], poly.shape[1] - 1
    inside = s <= 0.0
    live = np.arange(w) < count[:, None]
    s_p, s_q = s[:, :-1], s[:, 1:]
    crossing = live & (inside[:, :-1] != inside[:, 1:])
    t = np.clip(s_p / np.where(crossing, s_p - s_q, 1.0), 0.0, 1.0)
    # Each vertex emits itself if inside, then the crossing point of its outgoing edge if any;
    # kept candidates, in order, fill each row's first slots.
    cand = np.empty((m, 2 * w, 3))
    cand[:, 0::2] = poly[:, :-1]
    cand[:, 1::2] = poly[:, :-1] + t[..., None] * (poly[:, 1:] - poly[:, :-1])
    keep = np.empty((m, 2 * w), dtype=bool)
    keep[:, 0::2] = live & inside[:, :-1]
    keep[:, 1::2] = crossing
    new_count = keep.sum(axis=1)
    width = int(new_count.max()) + 1 if m else 1      # convex: at most one vertex more
    out = np.zeros((m, width, 3))
    out[np.arange(width) < new_count[:, None]] = cand[keep]
    out[np.arange(m), new_count] = out[:, 0]
    return out, new_count


def _polygon_areas(poly: np.ndarray, count: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Areas (M,) of closed planar polygons (M, W, 3) with normals n (M, 3): ½ |Σ n·(p_i × p_i+1)|."""
    a, b = poly[:, :-1], poly[:, 1:]
    triple = (n[:, None, 0] * (a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1])
              + n[:, None, 1] * (a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2])
              + n[:, None, 2] * (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]))
    return 0.5 * np.abs(np.where(np.arange(poly.shape[1] - 1) < count[:, None], triple, 0.0).sum(axis=1))


def _clip_by_planes(poly: np.ndarray, count: np.ndarray, src: np.ndarray, rows: tuple, planes: tuple,
                    same: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every polygon clipped by the 6 planes of the other box (`rows`: side, pair, face of each polygon;
    `planes`: normals and offsets by side, pair, plane); returns the buffer, the counts and `src`."""
    side, pair, face = rows
    clip_n, clip_d = planes
    for k in range(6):
        if not count.size:
            break
        sd, pr = side[src], pair[src]
        n_k = clip_n[sd, pr, k]
        # A's face i is not clipped by the plane of a B face it duplicates (d = +inf never cuts).
        d_k = np.where((sd == 0) & same[pr, face[src], k], np.inf, clip_d[sd, pr, k])
        width = int(count.max()) + 1
        s = _dot(poly[:, :width], n_k) - d_k[:, None]
        live = np.arange(width) < count[:, None]
        inside = s <= 0.0
        survives = (live & inside).any(axis=1)
        cut = np.flatnonzero(survives & (live & ~inside).any(axis=1))
        if cut.size:
            clipped, clipped_count = _clip(poly[cut, :width], count[cut], s[cut])
            if clipped.shape[1] > poly.shape[1]:
                poly = np.concatenate([poly, np.zeros((poly.shape[0], clipped.shape[1] - poly.shape[1], 3))], axis=1)
            poly[cut, :clipped.shape[1]] = clipped
            count[cut] = clipped_count
        count[~survives] = 0
        if (count == 0).mean() > 0.25:
            keep = count > 0
            poly, count, src = poly[keep], count[keep], src[keep]
    return poly, count, src


def _on_each_other(candidates, flat_a, flat_b, na, da, nb, db, eps) -> np.ndarray:
    """(N, 6, 6): A's face i and B's face j (of the candidate pairs only, the few nearly parallel
    ones) have their flattened vertices on each other's planes within eps (N,)."""
    out = np.zeros(candidates.shape, dtype=bool)
    n_i, i_i, j_i = np.nonzero(candidates)
    if n_i.size:
        on_a = np.abs(np.einsum("pkc,pc->pk", flat_b[n_i, j_i], na[n_i, i_i]) - da[n_i, i_i, None]).max(axis=1)
        on_b = np.abs(np.einsum("pkc,pc->pk", flat_a[n_i, i_i], nb[n_i, j_i]) - db[n_i, j_i, None]).max(axis=1)
        out[n_i, i_i, j_i] = (on_a <= eps[n_i]) & (on_b <= eps[n_i])
    return out


def _overlap_chunk(a: np.ndarray, b: np.ndarray):
    shift = a.mean(axis=1, keepdims=True)  # small coordinates: no cancellation far from the origin
    a, b = a - shift, b - shift
    eps = 1e-8 * np.maximum(_scale(a), _scale(b))
    na, da, qa = _face_planes(a)
    nb, db, qb = _face_planes(b)
    vol_a = (da * _quad_areas(qa, na)).sum(axis=1) / 3.0
    vol_b = (db * _quad_areas(qb, nb)).sum(axis=1) / 3.0

    # Each face projected onto its own plane (see the module docstring).
    flat_a = qa - (np.einsum("nfkc,nfc->nfk", qa, na) - da[..., None])[..., None] * na[:, :, None]
    flat_b = qb - (np.einsum("nfkc,nfc->nfk", qb, nb) - db[..., None])[..., None] * nb[:, :, None]

    # B's face j duplicates A's face i: same orientation and each face's vertices on the other's
    # plane. The flattened faces are compared, so that a box against itself dedups even when
    # float32 storage left its faces 1e-8 off planar.
    cos = np.einsum("nic,njc->nij", na, nb)
    planes = (flat_a, flat_b, na, da, nb, db, eps)
    same = _on_each_other(cos > 1.0 - 1e-6, *planes)
    keep_b = ~same.any(axis=1).ravel()                              # (N·6,)
    # B's face j on A's face plane i facing the other way: the boxes lie on either side of that
    # plane and meet in a face at most (volume 0), which clipping would leave to the rounding of
    # the two opposite faces' contributions.
    touch = _on_each_other(cos < -1.0 + 1e-6, *planes).any(axis=(1, 2))

    # Working set: one row per face polygon (A's 6 faces, then B's non-duplicate ones), each on its plane.
    m = a.shape[0]
    flat_a, flat_b = flat_a.reshape(-1, 4, 3), flat_b.reshape(-1, 4, 3)
    pair = np.concatenate([np.repeat(np.arange(m), 6), np.repeat(np.arange(m), 6)[keep_b]])
    face = np.concatenate([np.tile(np.arange(6), m), np.tile(np.arange(6), m)[keep_b]])
    side = np.concatenate([np.zeros(6 * m, dtype=np.int64), np.ones(int(keep_b.sum()), dtype=np.int64)])
    quads = np.concatenate([flat_a, flat_b[keep_b]])
    # Side 0 polygons (A's faces) are clipped by B's planes, side 1 (B's) by A's.
    clip_n, clip_d = np.stack([nb, na]), np.stack([db, da])       # (2, N, 6, 3), (2, N, 6)

    # Polygons live in a buffer with spare slots; `src` maps its rows to the polygons above. Rows
    # emptied by a clip keep count 0 until enough of them pile up to be worth compacting away.
    poly = np.zeros((quads.shape[0], 8, 3))
    poly[:, :4], poly[:, 4] = quads, quads[:, 0]
    count = np.full(quads.shape[0], 4)
    src = np.arange(quads.shape[0])
    poly, count, src = _clip_by_planes(poly, count, src, (side, pair, face), (clip_n, clip_d), same)
    width = int(count.max()) + 1 if count.size else 1
    own_n, own_d = (np.stack([na, nb])[side[src], pair[src], face[src]],
                    np.stack([da, db])[side[src], pair[src], face[src]])
    areas = _polygon_areas(poly[:, :width], count, own_n)
    inter = np.bincount(pair[src], weights=own_d * areas, minlength=m) / 3.0
    inter = np.where(touch, 0.0, np.clip(inter, 0.0, np.minimum(vol_a, vol_b)))
    return inter, inter / (vol_a + vol_b - inter)


def box3d_overlap(a: np.ndarray, b: np.ndarray, chunk: int = 8192, valid: np.ndarray | None = None):
    """Pairwise (row-by-row) overlap of (N, 8, 3) boxes -> (intersection volume (N,), IoU (N,)).

    Both are NaN where either box is invalid (see `box3d_validity`). `valid` (N,), when given, is
    that check's result for the pairs (a caller pairing few boxes many times checks each box once).
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 3 or a.shape[1:] != (8, 3):
        raise ValueError(f"box3d_overlap expects two (N, 8, 3) arrays, got {a.shape} and {b.shape}")
    valid = box3d_validity(a)[0] & box3d_validity(b)[0] if valid is None else np.asarray(valid, dtype=bool)
    inter = np.where(valid, 0.0, np.nan)
    iou = inter.copy()
    # Boxes whose axis-aligned bounds are apart do not overlap: no clipping needed.
    apart = ((a.min(axis=1) > b.max(axis=1)) | (b.min(axis=1) > a.max(axis=1))).any(axis=1)
    rows = np.flatnonzero(valid & ~apart)
    kernels = compiled_kernels(rows.size)
    if kernels is not None:
        kernels.overlap_rows(np.ascontiguousarray(a), np.ascontiguousarray(b), rows.astype(np.int64), inter, iou)
        return inter, iou
    for start in range(0, rows.size, chunk):
        r = rows[start:start + chunk]
        inter[r], iou[r] = _overlap_chunk(a[r], b[r])
    return inter, iou


def box3d_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 8, 3), (N, 8, 3) in Omni3D vertex order -> (N,) IoU of a[i] and b[i]; NaN if either is invalid."""
    return box3d_overlap(a, b)[1]
