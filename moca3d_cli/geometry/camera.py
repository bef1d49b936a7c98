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
