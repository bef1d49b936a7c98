"""The post-processor (DETR's PostProcess): the network's outputs for B boxes -> what every consumer reads.

Validation, eval, predict (one image or many), serve and the benchmarks decode the network here and
nowhere else (tests/test_structure.py holds them to it). In, per box:

* the network's `corners_px` (B, 8, 2), in the pixels of the model's letterbox frame (`input_size` px
  square, 512 in the paper), and `depths_virtual` (B, 8), MoCA3D's virtual depth Z·H/f_y;
* for MoCA3D-Cube also its own box (model/cube.py): `cube_corners_m` (B, 8, 3), `cube_centre_m`,
  `cube_size_m` (along the box's local x, y, z), `cube_rotation` (object -> camera), `cube_uncertainty`;
* its image's letterbox row (scale, pad_left, pad_top, ·) as samples.h5 stores it (`Letterbox.row`),
  the image's height in pixels and K (3, 3), the original image's.

Out, float64 numpy, B first:

* `corners_letterbox_px` (B, 8, 2), the network's corners as they are (what the metrics score);
  `corners_px` the same in original-image pixels; `depths_virtual`; `depths_m` metric depth for K;
  `corners_cam_m` (B, 8, 3) the corners unprojected with K; `valid` (B,) all of these finite;
* with `cuboids`, the rectified cuboid predict reports (the principal axes' vertex order, not the
  reference's mirrored yaw, then Kabsch; geometry/cuboid.py): `vertex_to_corner` (B, 8) the corner at
  each Omni3D vertex, `cuboid_cam_m` (B, 8, 3), its projection `cuboid_px`, `center_cam_m`,
  `dimensions_m` [w, h, l] and `R_cam`. A box that is not `valid` is not rectified (the SVDs would
  fail): NaN, order the identity. Validation and eval score their own rectification (metrics.py) and
  ask for none;
* for MoCA3D-Cube: `cube_corners_m`, its projection `cube_corners_px`, `cube_center_m`,
  `cube_dimensions_m` [w, h, l], `cube_R_cam`, `cube_uncertainty` and `cube_valid` (B,).

No I/O; the geometry is geometry/'s.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

from ..geometry import (
    cuboid_pose,
    from_letterbox_rows,
    infer_vertex_order,
    kabsch_cuboid,
    project,
    unproject,
    virtual_to_depth,
)

# What the post-processor reads of a network's outputs, with each box's shape.
OUTPUT_SHAPES = {"corners_px": (8, 2), "depths_virtual": (8,)}
CUBE_OUTPUT_SHAPES = {"cube_corners_m": (8, 3), "cube_centre_m": (3,), "cube_size_m": (3,), "cube_rotation": (3, 3),
                      "cube_uncertainty": ()}


def output_shapes(cube: bool) -> dict[str, tuple[int, ...]]:
    """The outputs `postprocess` reads of a MoCA3D (`cube` False) or MoCA3D-Cube network, by their per-box shape."""
    return {**OUTPUT_SHAPES, **(CUBE_OUTPUT_SHAPES if cube else {})}


def _float64(x) -> np.ndarray:
    if torch.is_tensor(x):
        return x.detach().to("cpu", torch.float64).numpy()
    return np.asarray(x, dtype=np.float64)


def postprocess(outputs: Mapping, letterbox, height_px, K, cuboids: bool = True) -> dict[str, np.ndarray]:
    """The network's `outputs` (tensors or arrays) for B boxes, each box's letterbox row (B, 4), image height
    (B,) and K (B, 3, 3) -> the arrays of the module docstring."""
    lb, K = _float64(letterbox), _float64(K)
    corners_lb = _float64(outputs["corners_px"])
    depths_virtual = _float64(outputs["depths_virtual"])
    corners_px = from_letterbox_rows(corners_lb, lb)
    depths_m = virtual_to_depth(depths_virtual, _float64(height_px), K[:, 1, 1])
    with np.errstate(over="ignore", invalid="ignore"):
        points = unproject(corners_px, depths_m, K)
    valid = (np.isfinite(corners_px).all(axis=(1, 2)) & np.isfinite(depths_m).all(axis=1)
             & np.isfinite(points).all(axis=(1, 2)))
    out = {"corners_letterbox_px": corners_lb, "corners_px": corners_px, "depths_virtual": depths_virtual,
           "depths_m": depths_m, "corners_cam_m": points, "valid": valid}
    if cuboids:
        out.update(rectified(points, valid, K))
    if "cube_corners_m" in outputs:
        out.update(cube_box({k: _float64(outputs[k]) for k in CUBE_OUTPUT_SHAPES}, K))
    return out


def rectified(points: np.ndarray, valid: np.ndarray, K: np.ndarray) -> dict[str, np.ndarray]:
    """The free corners `points` (B, 8, 3) rectified to cuboids where `valid`, with their pose and projection."""
    n = len(points)
    order = np.tile(np.arange(8), (n, 1))
    cuboid = np.full((n, 8, 3), np.nan)
    centre, dims, rot = np.full((n, 3), np.nan), np.full((n, 3), np.nan), np.full((n, 3, 3), np.nan)
    if valid.any():
        # The principal axes themselves (not the reference's mirrored yaw, which can spoil the fit).
        order[valid] = infer_vertex_order(points[valid], reference_yaw=False)
        cuboid[valid] = kabsch_cuboid(np.take_along_axis(points[valid], order[valid][..., None], axis=1))
        centre[valid], dims[valid], rot[valid] = cuboid_pose(cuboid[valid])
    with np.errstate(divide="ignore", invalid="ignore"):
        cuboid_px = project(cuboid, K)
    return {"vertex_to_corner": order, "cuboid_cam_m": cuboid, "cuboid_px": cuboid_px, "center_cam_m": centre,
            "dimensions_m": dims, "R_cam": rot}


def cube_box(cube: dict[str, np.ndarray], K: np.ndarray) -> dict[str, np.ndarray]:
    """MoCA3D-Cube's box, in the names and units of the rectified cuboid's ([w, h, l] = its size along local
    z, y, x: Omni3D's construction, geometry/cuboid.py `cuboid_pose`)."""
    corners = cube["cube_corners_m"]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        corners_px = project(corners, K)
    valid = (np.isfinite(corners).all(axis=(1, 2)) & np.isfinite(corners_px).all(axis=(1, 2))
             & np.isfinite(cube["cube_uncertainty"]))
    return {"cube_corners_m": corners, "cube_corners_px": corners_px, "cube_center_m": cube["cube_centre_m"],
            "cube_dimensions_m": cube["cube_size_m"][:, [2, 1, 0]], "cube_R_cam": cube["cube_rotation"],
            "cube_uncertainty": cube["cube_uncertainty"], "cube_valid": valid}
