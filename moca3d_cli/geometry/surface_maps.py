"""Dense per-cell targets of a rendered cuboid scene, for pretraining the demo backbone (no I/O).

The scene is what `moca3d synth` draws: opaque cuboids painted far to near (by centre depth), each
front-facing face a convex polygon. On a `cells`×`cells` grid over the letterbox, every cell centre
gets the targets of the object it shows:

  fg        1   1 where an object covers the cell centre
  offsets  16   (corner - cell centre) / OFFSET_SCALE_PX letterbox px, the 8 corners in canonical order
  depths    8   log virtual depth of the 8 corners (canonical order), minus LOG_DEPTH_CENTRE
  normal    3   camera-frame outward normal of the visible face
  heat      8   one Gaussian per canonical corner index (σ = HEAT_SIGMA_CELLS), max over objects; all cells

fg-only channels are 0 elsewhere. These are what MoCA3D's head reads off a box (where the corners
are, in its canonical order, and how far), so a backbone trained to carry them linearly gives the
head features that already hold the geometry.
"""

from __future__ import annotations

import cv2
import numpy as np

from .camera import depth_to_virtual
from .corners import canonical_order
from .letterbox import Letterbox

# The six faces of the Omni3D vertex order (v0..v3 near face z = -w/2, v4..v7 far face), as
# `moca3d synth` paints them.
FACES = ((0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (3, 2, 6, 7), (0, 3, 7, 4), (1, 2, 6, 5))
MIN_DRAWN_Z_M = 0.05             # synth skips a cuboid with a corner nearer than this
OFFSET_SCALE_PX = 128.0
LOG_DEPTH_CENTRE = 3.0           # log virtual depth of a typical synth object (e^3 = 20)
HEAT_SIGMA_CELLS = 1.0
CHANNELS = {"fg": 1, "offsets": 16, "depths": 8, "normal": 3, "heat": 8}
NUM_CHANNELS = sum(CHANNELS.values())


def channel_slices() -> dict[str, slice]:
    out, start = {}, 0
    for name, n in CHANNELS.items():
        out[name] = slice(start, start + n)
        start += n
    return out


def _cell_centres_px(cells: int, size: int) -> np.ndarray:
    """(cells, cells, 2) letterbox pixel (u, v) of each cell centre."""
    step = size / cells
    c = (np.arange(cells) + 0.5) * step
    return np.stack(np.meshgrid(c, c), axis=-1)


def scene_targets(corners_cam_m: list[np.ndarray], centre_z_m: list[float], K: np.ndarray, lb: Letterbox,
                  cells: int) -> np.ndarray:
    """(NUM_CHANNELS, cells, cells) float32 targets of one image.

    corners_cam_m: each object's (8, 3) Omni3D `bbox3D_cam` in the image's camera frame; centre_z_m
    their centre depths (the paint order); K the image's intrinsics; lb its letterbox.
    """
    sl = channel_slices()
    out = np.zeros((NUM_CHANNELS, cells, cells), dtype=np.float32)
    owner = np.full((cells, cells), -1, dtype=np.int32)
    normals = np.zeros((cells, cells, 3), dtype=np.float32)
    cell_px = lb.size / cells
    drawn = [k for k in sorted(range(len(corners_cam_m)), key=lambda i: -centre_z_m[i])
             if np.asarray(corners_cam_m[k])[:, 2].min() >= MIN_DRAWN_Z_M]
    uv_lb = {}
    for k in drawn:
        corners = np.asarray(corners_cam_m[k], dtype=np.float64)
        uv = corners @ np.asarray(K, dtype=np.float64).T
        uv_lb[k] = lb.to_letterbox_px(uv[:, :2] / uv[:, 2:])
        pts = np.round(uv_lb[k] / cell_px * 16).astype(np.int32)
        for face in map(list, FACES):
            # The object-frame normal in the camera frame: the direction from the centre to the face.
            n_cam = corners[face].mean(axis=0) - corners.mean(axis=0)
            n_cam /= max(np.linalg.norm(n_cam), 1e-12)
            if n_cam @ corners[face].mean(axis=0) >= 0:
                continue                          # faces away from the camera
            mask = np.zeros((cells, cells), dtype=np.uint8)
            # Cell (i, j) covers [j, j+1) × [i, i+1) in grid units; its centre is at +0.5, so shift by half a cell.
            cv2.fillConvexPoly(mask, pts[face] - 8, 1, cv2.LINE_8, shift=4)
            hit = mask.astype(bool)
            owner[hit] = k
            normals[hit] = n_cam
    centres = _cell_centres_px(cells, lb.size)
    fg = owner >= 0
    out[sl["fg"]][0] = fg
    out[sl["normal"]] = np.where(fg[None], normals.transpose(2, 0, 1), 0.0)
    heat = out[sl["heat"]]
    for k in drawn:
        order = canonical_order(uv_lb[k])
        uv = uv_lb[k][order]
        depth = depth_to_virtual(np.asarray(corners_cam_m[k], dtype=np.float64)[order, 2], lb.height, K[1][1])
        mine = owner == k
        offsets = (uv[None, None] - centres[:, :, None]) / OFFSET_SCALE_PX      # (cells, cells, 8, 2)
        out[sl["offsets"]][:, mine] = offsets[mine].reshape(-1, 16).T
        out[sl["depths"]][:, mine] = (np.log(depth) - LOG_DEPTH_CENTRE)[:, None]
        d2 = ((centres[:, :, None] - uv[None, None]) ** 2).sum(-1) / (HEAT_SIGMA_CELLS * cell_px) ** 2
        np.maximum(heat, np.exp(-0.5 * d2).transpose(2, 0, 1), out=heat)
    return out
