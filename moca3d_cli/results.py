"""What predict, serve and the `Predictor` give back per box: `BoxResult` (with its rectified `Cuboid` and, for a
MoCA3D-Cube checkpoint, the adapter's own `CubeBox`), and its JSON (`BoxResult.to_dict`, the names predict's
files and serve's answers use). Built from the post-processor's arrays (model/postprocess.py)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .draw import cuboid_edges
from .inputs import Boxes


@dataclass(frozen=True)
class Cuboid:
    """The rectified 3D box in the camera frame (metres), in Omni3D vertex order."""

    center_cam_m: np.ndarray      # (3,)
    dimensions_m: np.ndarray      # (3,) [w, h, l] as Omni3D
    R_cam: np.ndarray             # (3, 3) object -> camera rotation
    corners_cam_m: np.ndarray     # (8, 3) metres, Omni3D vertex order
    corners_px: np.ndarray        # (8, 2) its projection, original pixels
    vertex_to_corner: np.ndarray  # (8,) the predicted canonical corner at each Omni3D vertex


@dataclass(frozen=True)
class CubeBox:
    """MoCA3D-Cube's parametric box (its adapter's centre, size and rotation), camera frame, Omni3D vertex order."""

    center_cam_m: np.ndarray      # (3,)
    dimensions_m: np.ndarray      # (3,) [w, h, l] as Omni3D
    R_cam: np.ndarray             # (3, 3) object -> camera rotation
    corners_cam_m: np.ndarray     # (8, 3) metres
    corners_px: np.ndarray        # (8, 2) its projection, original pixels
    uncertainty: float            # the adapter's μ (its loss weight e^(−μ)): larger, less sure
    valid: bool = True            # False: not finite


def _round(x, digits: int | None):
    a = np.asarray(x, dtype=np.float64)
    return (a if digits is None else np.round(a, digits)).tolist()


@dataclass(frozen=True)
class BoxResult:
    """One box's prediction; arrays in original-image pixels and metres (camera frame, x right, y down)."""

    box_px: np.ndarray            # (4,) x1, y1, x2, y2 as used: the box given, clipped to the image
    corners_px: np.ndarray        # (8, 2) canonical order: the 4 lowest corners in the image by u, then the 4 upper
    depths_m: np.ndarray          # (8,) metric depth of each corner (for K, or the assumed virtual camera)
    depths_virtual: np.ndarray    # (8,) the network's virtual depth Z·H/f_y
    corners_cam_m: np.ndarray     # (8, 3) metres, the corners unprojected with K
    cuboid: Cuboid
    K: np.ndarray                 # (3, 3) the intrinsics used
    K_assumed: bool               # True: no K given, MoCA3D's virtual camera (f = H, centred) was assumed
    valid: bool = True            # False: the network returned non-finite values (arrays are NaN)
    clipped: bool = False         # True: the box given ran past the image's edge and was clipped to it
    index: int = 0                # the box's position among those given (a box wholly outside has no result)
    cube: CubeBox | None = None   # a MoCA3D-Cube checkpoint's own box (None: a MoCA3D checkpoint)

    def to_dict(self, digits: int | None = None) -> dict:
        """The box as JSON-ready lists, with the names `predict`'s files use (`digits`: pixels to
        `digits` decimals, metres to one more, rotations to three more; None: full precision).
        A box whose outputs were not finite has nulls and valid false; a MoCA3D-Cube checkpoint's box
        adds `cube` (null where not finite)."""
        px, m, r = (None, None, None) if digits is None else (digits, digits + 1, digits + 3)
        extra = {} if self.cube is None else {"cube": _cube_dict(self.cube, px, m, r) if self.valid else None}
        if not self.valid:
            return {"box_px": _round(self.box_px, px), "clipped": self.clipped, "valid": False,
                    **dict.fromkeys(("corners_px", "depths_virtual", "depths_m", "corners_cam_m", "edges", "cuboid")),
                    **extra}
        c = self.cuboid
        return {"box_px": _round(self.box_px, px), "clipped": self.clipped, "valid": True,
                "corners_px": _round(self.corners_px, px),
                "depths_virtual": _round(self.depths_virtual, m),
                "depths_m": _round(self.depths_m, m),
                "corners_cam_m": _round(self.corners_cam_m, m),
                "edges": cuboid_edges(c.vertex_to_corner).tolist(),
                "cuboid": {"vertex_to_corner": np.asarray(c.vertex_to_corner).tolist(),
                           "corners_cam_m": _round(c.corners_cam_m, m),
                           "corners_px": _round(c.corners_px, px),
                           "center_cam_m": _round(c.center_cam_m, m),
                           "dimensions_m": _round(c.dimensions_m, m),
                           "R_cam": _round(c.R_cam, r)},
                **extra}


def _cube_dict(c: CubeBox, px, m, r) -> dict | None:
    if not c.valid:
        return None
    return {"corners_cam_m": _round(c.corners_cam_m, m), "corners_px": _round(c.corners_px, px),
            "center_cam_m": _round(c.center_cam_m, m), "dimensions_m": _round(c.dimensions_m, m),
            "R_cam": _round(c.R_cam, r), "uncertainty": _round(c.uncertainty, m)}


class ImageResults(list):
    """One image's `BoxResult`s, one per box kept (in the order given), and how many boxes lay wholly outside it."""

    def __init__(self, results=(), dropped_outside: int = 0):
        super().__init__(results)
        self.dropped_outside = dropped_outside


def box_results(boxes, dec: dict, K: np.ndarray, assumed: bool) -> ImageResults:
    """The post-processor's arrays (with cuboids) for one image's `Boxes` (or a plain (B, 4) array: none clipped)
    -> one `BoxResult` per box."""
    if not isinstance(boxes, Boxes):
        boxes = Boxes(np.asarray(boxes, np.float64).reshape(-1, 4), np.arange(len(boxes)),
                      np.zeros(len(boxes), bool), 0)
    out = ImageResults(dropped_outside=boxes.dropped_outside)
    for i in range(len(boxes)):
        cub = Cuboid(dec["center_cam_m"][i], dec["dimensions_m"][i], dec["R_cam"][i], dec["cuboid_cam_m"][i],
                     dec["cuboid_px"][i], dec["vertex_to_corner"][i])
        cube = None if "cube_corners_m" not in dec else CubeBox(
            dec["cube_center_m"][i], dec["cube_dimensions_m"][i], dec["cube_R_cam"][i], dec["cube_corners_m"][i],
            dec["cube_corners_px"][i], float(dec["cube_uncertainty"][i]), bool(dec["cube_valid"][i]))
        out.append(BoxResult(boxes.boxes_px[i], dec["corners_px"][i], dec["depths_m"][i], dec["depths_virtual"][i],
                             dec["corners_cam_m"][i], cub, K, assumed, bool(dec["valid"][i]),
                             bool(boxes.clipped[i]), int(boxes.index[i]), cube))
    return out
