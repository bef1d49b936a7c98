"""geometry's per-instance loops compiled with numba: iou3d's validity check and exact overlap, one
box or pair at a time, and cuboid's 8×8 Hungarian matchings.

For IoU3D, the same computations as iou3d's numpy path, in the same order (results agree to rounding, far
inside 1e-9): per pair, the two boxes' face planes, the duplicate- and touching-face tests, Sutherland–Hodgman
clipping of each face by the other box's planes and the divergence-theorem volume. The numpy path
does this for all pairs at once and pays for the padding and gathers of a ragged batch; here each
polygon is clipped in a small buffer that no clip can outgrow (a clip at most doubles a polygon's
vertices: 4 · 2⁶ = 256).

Compiled code is cached (numba's `cache=True`: beside this file when its folder is writable, else
in the user's cache folder), so only the first call on a machine pays the compile. Where no cache
folder is writable (a read-only install and home), numba refuses `cache=True` when the function is
decorated; the kernels are then compiled without a cache, in every process that uses them, and
geometry.compiled keeps all but the largest batches on numpy.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .corners import FACES

# The 4 vertices off each face, for the supporting-plane test.
OFF_FACE = np.array([[v for v in range(8) if v not in face] for face in FACES.tolist()])
MAX_VERTICES = 256


def _jit(fn):
    try:
        return njit(cache=True, nogil=True)(fn)
    except RuntimeError:                           # "cannot cache function ...: no locator available"
        return njit(nogil=True)(fn)


@_jit
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@_jit
def _esum(p0, p1, p2):
    """p0 + p1 + p2 in the order numpy's einsum sums a length-3 contraction, so that both paths round
    alike: nearly coincident faces (float32 ground truth) amplify a last-bit difference enormously."""
    return (p0 + p2) + p1


@_jit
def _dot(x, k, n, f):
    """x[k] · n[f] for rows of (·, 3) arrays, summed as einsum."""
    return _esum(x[k, 0] * n[f, 0], x[k, 1] * n[f, 1], x[k, 2] * n[f, 2])


@_jit
def _mean8(x):
    """The centroid of the 8 rows of x (8, 3), as three scalars."""
    c0, c1, c2 = 0.0, 0.0, 0.0
    for v in range(8):
        c0, c1, c2 = c0 + x[v, 0], c1 + x[v, 1], c2 + x[v, 2]
    return c0 / 8.0, c1 / 8.0, c2 / 8.0


@_jit
def _centre(box, shift, out):
    """box − shift's centroid into out (8, 3); returns the box's size (2 × the largest vertex distance)."""
    m0, m1, m2 = _mean8(shift)
    for v in range(8):
        out[v, 0], out[v, 1], out[v, 2] = box[v, 0] - m0, box[v, 1] - m1, box[v, 2] - m2
    c0, c1, c2 = _mean8(out)
    far = 0.0
    for v in range(8):
        far = max(far, (out[v, 0] - c0) ** 2 + (out[v, 1] - c1) ** 2 + (out[v, 2] - c2) ** 2)
    return 2.0 * np.sqrt(far)


@_jit
def _planes(x, n, d, area):
    """Outward unit normals n (6, 3), offsets d (6,) and quad areas (6,) of a box's faces
    (iou3d._face_planes); returns the volume."""
    c0, c1, c2 = _mean8(x)
    volume = 0.0
    for f in range(6):
        i0, i1, i2, i3 = FACES[f, 0], FACES[f, 1], FACES[f, 2], FACES[f, 3]
        w0, w1, w2 = _cross(x[i2, 0] - x[i0, 0], x[i2, 1] - x[i0, 1], x[i2, 2] - x[i0, 2],
                            x[i3, 0] - x[i1, 0], x[i3, 1] - x[i1, 1], x[i3, 2] - x[i1, 2])
        norm = max(np.sqrt(w0 * w0 + w1 * w1 + w2 * w2), 1e-300)
        n0, n1, n2 = w0 / norm, w1 / norm, w2 / norm
        dd = _esum(n0 * ((x[i0, 0] + x[i1, 0] + x[i2, 0] + x[i3, 0]) / 4.0),
                   n1 * ((x[i0, 1] + x[i1, 1] + x[i2, 1] + x[i3, 1]) / 4.0),
                   n2 * ((x[i0, 2] + x[i1, 2] + x[i2, 2] + x[i3, 2]) / 4.0))
        sign = -1.0 if _esum(n0 * c0, n1 * c1, n2 * c2) > dd else 1.0
        n[f, 0], n[f, 1], n[f, 2], d[f] = sign * n0, sign * n1, sign * n2, sign * dd
        area[f] = 0.5 * abs(_esum(w0 * n[f, 0], w1 * n[f, 1], w2 * n[f, 2]))
        volume += d[f] * area[f]
    return volume / 3.0


@_jit
def _validity_code(box, planar_rtol, min_area, x, n, d, area):
    """iou3d.box3d_validity's first failing check for one box, as an index into iou3d.REASONS (0: valid);
    x (8, 3), n (6, 3), d (6,), area (6,) are scratch."""
    for v in range(8):
        for c in range(3):
            if not np.isfinite(box[v, c]):
                return 1
    size = max(_centre(box, box, x), 1e-300)
    volume = _planes(x, n, d, area)
    tri_area, off_plane, convex, supporting = np.inf, 0.0, True, True
    for f in range(6):
        q = FACES[f]
        for p in range(1, 3):                # the triangles (0, 1, 2) and (0, 2, 3)
            t0, t1, t2 = _cross(x[q[p], 0] - x[q[0], 0], x[q[p], 1] - x[q[0], 1], x[q[p], 2] - x[q[0], 2],
                                x[q[p + 1], 0] - x[q[0], 0], x[q[p + 1], 1] - x[q[0], 1], x[q[p + 1], 2] - x[q[0], 2])
            tri_area = min(tri_area, 0.5 * np.sqrt(t0 * t0 + t1 * t1 + t2 * t2))
        # Convex quad: every turn along the cycle has the sense of the diagonal normal.
        w0, w1, w2 = _cross(x[q[2], 0] - x[q[0], 0], x[q[2], 1] - x[q[0], 1], x[q[2], 2] - x[q[0], 2],
                            x[q[3], 0] - x[q[1], 0], x[q[3], 1] - x[q[1], 1], x[q[3], 2] - x[q[1], 2])
        for k in range(4):
            off_plane = max(off_plane, abs(_dot(x, q[k], n, f) - d[f]))
            i, j, m = q[k], q[(k + 1) % 4], q[(k + 2) % 4]
            t0, t1, t2 = _cross(x[j, 0] - x[i, 0], x[j, 1] - x[i, 1], x[j, 2] - x[i, 2],
                                x[m, 0] - x[j, 0], x[m, 1] - x[j, 1], x[m, 2] - x[j, 2])
            convex &= _esum(t0 * w0, t1 * w1, t2 * w2) > 0
            supporting &= _dot(x, OFF_FACE[f, k], n, f) - d[f] < -1e-6 * size
    if volume <= 1e-9 * size ** 3:
        return 2
    if tri_area <= max(1e-9 * size ** 2, min_area):
        return 3
    if off_plane > planar_rtol * size:
        return 4
    if not (convex and supporting):
        return 5
    return 0


@_jit
def validity_codes(boxes, planar_rtol, min_area):
    """(N, 8, 3) float64 -> (N,) int8 indices into iou3d.REASONS."""
    out = np.empty(boxes.shape[0], dtype=np.int8)
    x, n, d, area = np.empty((8, 3)), np.empty((6, 3)), np.empty(6), np.empty(6)
    for i in range(boxes.shape[0]):
        out[i] = _validity_code(boxes[i], planar_rtol, min_area, x, n, d, area)
    return out


@_jit
def _flatten(x, n, d, out):
    """Each face's 4 vertices projected onto its own plane: out (24, 3), face f in rows 4f..4f+3."""
    for f in range(6):
        for k in range(4):
            off = _dot(x, FACES[f, k], n, f) - d[f]
            for c in range(3):
                out[4 * f + k, c] = x[FACES[f, k], c] - off * n[f, c]


@_jit
def _off_plane(flat, f, n, d, g):
    """The largest distance of face f's flattened vertices (flat rows 4f..4f+3) from plane g of (n, d)."""
    worst = 0.0
    for k in range(4 * f, 4 * f + 4):
        worst = max(worst, abs(_dot(flat, k, n, g) - d[g]))
    return worst


@_jit
def _clip_area(flat, f, own_n, clip_n, clip_d, skip, buf, s):
    """Area of face f (flat rows 4f..4f+3) clipped to n·x ≤ d for the 6 planes (clip_n, clip_d) not
    `skip`ped: Sutherland–Hodgman, the polygon alternating between buf[0] and buf[1]."""
    count, cur = 4, 0
    for k in range(4):
        for c in range(3):
            buf[0, k, c] = flat[4 * f + k, c]
    for k in range(6):
        if skip[k]:
            continue
        poly, out = buf[cur], buf[1 - cur]
        for c in range(3):
            poly[count, c] = poly[0, c]
        any_in, any_out = False, False
        for i in range(count + 1):             # summed in order, as iou3d._dot
            s[i] = poly[i, 0] * clip_n[k, 0] + poly[i, 1] * clip_n[k, 1] + poly[i, 2] * clip_n[k, 2] - clip_d[k]
            if i < count:
                any_in |= s[i] <= 0.0
                any_out |= s[i] > 0.0
        if not any_in:
            return 0.0
        if not any_out:
            continue
        new = 0
        for i in range(count):
            if s[i] <= 0.0:
                for c in range(3):
                    out[new, c] = poly[i, c]
                new += 1
            if (s[i] <= 0.0) != (s[i + 1] <= 0.0):
                t = min(max(s[i] / (s[i] - s[i + 1]), 0.0), 1.0)
                for c in range(3):
                    out[new, c] = poly[i, c] + t * (poly[i + 1, c] - poly[i, c])
                new += 1
        count, cur = new, 1 - cur
    poly = buf[cur]
    for c in range(3):
        poly[count, c] = poly[0, c]
    triple = 0.0
    for i in range(count):
        triple += (own_n[f, 0] * (poly[i, 1] * poly[i + 1, 2] - poly[i, 2] * poly[i + 1, 1])
                   + own_n[f, 1] * (poly[i, 2] * poly[i + 1, 0] - poly[i, 0] * poly[i + 1, 2])
                   + own_n[f, 2] * (poly[i, 0] * poly[i + 1, 1] - poly[i, 1] * poly[i + 1, 0]))
    return 0.5 * abs(triple)


@_jit
def _pair_overlap(a_in, b_in, x, n, d, area, flat, same, buf, s):
    """(intersection volume, IoU) of two valid boxes (iou3d._overlap_chunk for one pair); the rest
    is scratch, index 0 for box a and 1 for box b."""
    # Both shifted by a's centroid: small coordinates, no cancellation far from the origin.
    eps = 1e-8 * max(_centre(a_in, a_in, x[0]), _centre(b_in, a_in, x[1]))
    vol_a, vol_b = _planes(x[0], n[0], d[0], area[0]), _planes(x[1], n[1], d[1], area[1])
    _flatten(x[0], n[0], d[0], flat[0])
    _flatten(x[1], n[1], d[1], flat[1])
    # B's face j duplicates A's face i: same orientation and each on the other's plane (iou3d's docstring).
    keep_b = same[6]
    keep_b[:] = True
    for i in range(6):
        for j in range(6):
            cos = _dot(n[0], i, n[1], j)
            on = (abs(cos) > 1.0 - 1e-6 and _off_plane(flat[1], j, n[0], d[0], i) <= eps
                  and _off_plane(flat[0], i, n[1], d[1], j) <= eps)
            if on and cos < 0:               # touching across a face plane: volume 0 (iou3d's docstring)
                return 0.0, 0.0
            same[i, j] = on
            keep_b[j] &= not on
    no_skip = same[7]
    no_skip[:] = False
    total = 0.0
    for f in range(6):                       # A's faces clipped by B's planes, bar the ones they duplicate
        total += d[0, f] * _clip_area(flat[0], f, n[0], n[1], d[1], same[f], buf, s)
    for f in range(6):
        if keep_b[f]:
            total += d[1, f] * _clip_area(flat[1], f, n[1], n[0], d[0], no_skip, buf, s)
    inter = min(max(total / 3.0, 0.0), min(vol_a, vol_b))
    return inter, inter / (vol_a + vol_b - inter)


@_jit
def overlap_rows(a, b, rows, inter, iou):
    """Writes inter[r], iou[r] for the pairs (a[r], b[r]) of `rows`; a, b (N, 8, 3) float64 valid boxes."""
    x, n, d, area = np.empty((2, 8, 3)), np.empty((2, 6, 3)), np.empty((2, 6)), np.empty((2, 6))
    flat, same = np.empty((2, 24, 3)), np.empty((8, 6), dtype=np.bool_)
    buf, s = np.empty((2, MAX_VERTICES + 1, 3)), np.empty(MAX_VERTICES + 1)
    for r in rows:
        inter[r], iou[r] = _pair_overlap(a[r], b[r], x, n, d, area, flat, same, buf, s)


@_jit
def _augmenting_path(cost, u, v, path, row4col, shortest, i, seen_row, seen_col, remaining):
    """The shortest augmenting path from row i (Crouse's algorithm as scipy's rectangular_lsap
    runs it, ties included): (sink column, its path length)."""
    n = cost.shape[1]
    for it in range(n):                      # reversed: a constant matrix gives the identity, as scipy
        remaining[it] = n - it - 1
    seen_row[:], seen_col[:], shortest[:] = False, False, np.inf
    n_remaining, min_val, sink = n, 0.0, -1
    while sink == -1:
        index, lowest = -1, np.inf
        seen_row[i] = True
        for it in range(n_remaining):
            j = remaining[it]
            r = min_val + cost[i, j] - u[i] - v[j]
            if r < shortest[j]:
                path[j], shortest[j] = i, r
            # among equal lengths, a free column (a new sink) first
            if shortest[j] < lowest or (shortest[j] == lowest and row4col[j] == -1):
                lowest, index = shortest[j], it
        min_val = lowest
        j = remaining[index]
        if row4col[j] == -1:
            sink = j
        else:
            i = row4col[j]
        seen_col[j] = True
        n_remaining -= 1
        remaining[index] = remaining[n_remaining]
    return sink, min_val


@_jit
def _assign(cost, col4row, u, v, shortest, path, row4col, remaining, seen_row, seen_col):
    """Minimum-cost perfect matching of one finite square matrix into col4row (row i ↔ column
    col4row[i]); the other arguments are scratch of length n."""
    n = cost.shape[0]
    u[:], v[:], path[:], row4col[:], col4row[:] = 0.0, 0.0, -1, -1, -1
    for row in range(n):
        sink, min_val = _augmenting_path(cost, u, v, path, row4col, shortest, row, seen_row, seen_col, remaining)
        u[row] += min_val                    # the dual variables
        for i in range(n):
            if seen_row[i] and i != row:
                u[i] += min_val - shortest[col4row[i]]
        for j in range(n):
            if seen_col[j]:
                v[j] -= min_val - shortest[j]
        j = sink                             # augment along the path
        while True:
            i = path[j]
            row4col[j] = i
            col4row[i], j = j, col4row[i]
            if i == row:
                break


@_jit
def linear_assignment(cost, perm):
    """cost (N, n, n) finite float64 -> perm (N, n) int64: cuboid.linear_assignment's matching per instance."""
    n = cost.shape[1]
    u, v, shortest = np.empty(n), np.empty(n), np.empty(n)
    path, row4col, remaining = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
    seen_row, seen_col = np.empty(n, dtype=np.bool_), np.empty(n, dtype=np.bool_)
    for k in range(cost.shape[0]):
        _assign(cost[k], perm[k], u, v, shortest, path, row4col, remaining, seen_row, seen_col)


# False where numba found no writable cache folder: each process then compiles the kernels anew
# (geometry.compiled weighs that cost).
CACHED = all(f.stats.cache_path is not None for f in (validity_codes, overlap_rows, linear_assignment))
