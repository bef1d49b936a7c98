"""Pinhole camera: projection, unprojection and MoCA3D's virtual depth (all vectorised, numpy)."""

from __future__ import annotations

import numpy as np

# MoCA3D's virtual camera (docs/formats.md): depth is defined for f_v px of focal length at an image
# H_v px high, the paper's 512 both, so virtual depth = Z·H/f_y for any real camera and any letterbox side.
VIRTUAL_FOCAL_PX = 512.0
VIRTUAL_HEIGHT_PX = 512.0


def project(points_cam_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (…, N, 3) with K (…, 3, 3) -> pixels (…, N, 2). No rounding, no clamping."""
    p = np.einsum("...ij,...nj->...ni", np.asarray(K, dtype=np.float64), np.asarray(points_cam_m, dtype=np.float64))
    return p[..., :2] / p[..., 2:3]


def unproject(uv_px: np.ndarray, depth_m: np.ndarray, K: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Pixels (…, N, 2) + metric depth Z (…, N) -> camera-frame points (…, N, 3).

    Uses fx + eps, fy + eps in the division, as the reference evaluation does.
    """
    K = np.asarray(K, dtype=np.float64)
    fx, fy = K[..., 0, 0, None], K[..., 1, 1, None]
    cx, cy = K[..., 0, 2, None], K[..., 1, 2, None]
    uv = np.asarray(uv_px, dtype=np.float64)
    z = np.asarray(depth_m, dtype=np.float64)
    x = (uv[..., 0] - cx) * z / (fx + eps)
    y = (uv[..., 1] - cy) * z / (fy + eps)
    return np.stack([x, y, z], axis=-1)


def virtual_scale(height_px, fy_px):
    """(H / f_y)·(f_v / H_v): metric depth × this = MoCA3D's virtual depth."""
    return (np.asarray(height_px, dtype=np.float64) / np.asarray(fy_px, dtype=np.float64)
            * (VIRTUAL_FOCAL_PX / VIRTUAL_HEIGHT_PX))


def depth_to_virtual(depth_m, height_px, fy_px, min_depth_m: float = 1e-3):
    """Virtual depth max(Z, 1e-3)·H/f_y (…, N), with H (…) the original image height."""
    scale = np.asarray(virtual_scale(height_px, fy_px))[..., None]
    return np.maximum(np.asarray(depth_m, dtype=np.float64), min_depth_m) * scale


def virtual_to_depth(depth_virtual, height_px, fy_px):
    """Inverse of `depth_to_virtual` (without the clamp): virtual (…, N) -> metres."""
    scale = np.asarray(virtual_scale(height_px, fy_px))[..., None]
    return np.asarray(depth_virtual, dtype=np.float64) / scale


# A focal length outside this multiple of the image height is a typo, not a lens (FOV 180° .. 0.06°):
# it would push metric depths to overflow and the JSON to `Infinity`.
FOCAL_PER_HEIGHT_RANGE = (0.01, 1000.0)
# A principal point this many image sides outside the picture is no camera of it.
PRINCIPAL_POINT_SIDES = 10.0
# |skew| at most this multiple of fx (real sensors: 0); 1e300 would send corners to -1e298.
MAX_SKEW_PER_FX = 1.0
# How far the zeros and the 1 of K's pattern may stray (a rounding in a JSON writer, not another matrix).
PATTERN_TOL = 1e-6


def intrinsics_fault(K, width: int, height: int) -> str | None:
    """What keeps `K` from being a pinhole camera of a width x height image, or None.

    A camera is [[fx, s, cx], [0, fy, cy], [0, 0, 1]]: positive focal lengths within FOCAL_PER_HEIGHT_RANGE
    of the height, a bounded skew, a principal point near the picture. A last row [0, 0, 0] gives no depth,
    [0, 0, -1] a mirrored projection: both are refused, as is anything not finite."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        return "expected a finite 3x3 intrinsics matrix [[fx,0,cx],[0,fy,cy],[0,0,1]]"
    if np.abs(K[2] - (0.0, 0.0, 1.0)).max() > PATTERN_TOL:
        return f"last row is {K[2].tolist()}, a camera's is [0, 0, 1]"
    lo, hi = FOCAL_PER_HEIGHT_RANGE
    for name, f in (("fx", K[0, 0]), ("fy", K[1, 1])):
        if not lo * height <= f <= hi * height:
            return (f"{name} = {f:g} px is not a camera's focal length for a {height} px high image "
                    f"(expected {lo * height:g} .. {hi * height:g} px)")
    if abs(K[1, 0]) > PATTERN_TOL * K[1, 1]:
        return f"K[1][0] = {K[1, 0]:g}, a camera's is 0"
    if abs(K[0, 1]) > MAX_SKEW_PER_FX * K[0, 0]:
        return f"skew K[0][1] = {K[0, 1]:g} px is over {MAX_SKEW_PER_FX:g} x fx; a camera's is about 0"
    for name, c, size in (("cx", K[0, 2], width), ("cy", K[1, 2], height)):
        if not -PRINCIPAL_POINT_SIDES * size <= c <= (PRINCIPAL_POINT_SIDES + 1) * size:
            return f"{name} = {c:g} px is far outside the {width}x{height} image"
    return None
