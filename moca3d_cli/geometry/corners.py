"""Corner orderings: MoCA3D's canonical 2D order, the flip re-index and a box's faces.

Canonical order (the reference's `ordering_new`): stable sort of the 8 projected corners by v
descending; the first four (lowest on screen) are "bottom", the rest "top"; each group is then
stable-sorted by u ascending. Final order: bottom by u, then top by u. Ties keep the incoming
(Omni3D vertex) order.
"""

from __future__ import annotations

import numpy as np

# The six faces of a box in Omni3D vertex order as vertex cycles (pytorch3d's `_box_planes`).
FACES = np.array([[0, 1, 2, 3], [3, 2, 6, 7], [0, 1, 5, 4], [0, 3, 7, 4], [1, 2, 6, 5], [4, 5, 6, 7]])
# Horizontal flip reverses left-to-right inside the bottom and the top quartet.
FLIP_INDEX = np.array([3, 2, 1, 0, 7, 6, 5, 4])


def canonical_order(uv: np.ndarray) -> np.ndarray:
    """(…, 8, 2) corners -> (…, 8) permutation `order` such that `uv[..., order, :]` is canonical.

    Vectorised over the leading axes; identical to Python's stable `sorted` for ties.
    """
    uv = np.asarray(uv, dtype=np.float64)
    by_v = np.argsort(-uv[..., 1], axis=-1, kind="stable")                    # v descending, stable
    u_sorted_by_v = np.take_along_axis(uv[..., 0], by_v, axis=-1)
    bottom = np.take_along_axis(by_v[..., :4], np.argsort(u_sorted_by_v[..., :4], axis=-1, kind="stable"), axis=-1)
    top = np.take_along_axis(by_v[..., 4:], np.argsort(u_sorted_by_v[..., 4:], axis=-1, kind="stable"), axis=-1)
    return np.concatenate([bottom, top], axis=-1)
