"""Rotations and parametric boxes for MoCA3D-Cube (torch, batched, differentiable; no I/O).

Camera frame as Omni3D: +x right, +y down, +z forward. A box is (centre, size, R) with size
(s_x, s_y, s_z) along the object's local axes and R the object-to-camera rotation (columns = local
axes in the camera frame); its corners are R·(signs ⊙ size/2) + centre in Omni3D / pytorch3d vertex
order, so `box_corners(*box_parameters(c))` gives back Omni3D's `bbox3D_cam` c.

Allocentric rotation (Cube R-CNN, MoCA3D-Cube): the rotation relative to the ray through the box
centre, R_ego = R_y(yaw of the ray)·R_allo with the ray yaw atan2(x, z). An object that keeps its
allocentric rotation looks the same wherever it moves in the image.

6D representation (Zhou et al., as pytorch3d's rotation_6d_to_matrix): two 3-vectors, Gram-Schmidt,
the results are the matrix's *rows*.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .cuboid import TEMPLATE_SIGNS

_HALF_SIGNS = torch.as_tensor(0.5 * TEMPLATE_SIGNS)


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(…, 6) -> (…, 3, 3) rotation (rows b1, b2, b3; b1 ∥ the first vector)."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-2)


def yaw_matrix(yaw: torch.Tensor) -> torch.Tensor:
    """(…,) angles -> (…, 3, 3) rotations about the camera's y axis, taking +z to (sin, 0, cos)."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    zero, one = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack([torch.stack([c, zero, s], -1),
                        torch.stack([zero, one, zero], -1),
                        torch.stack([-s, zero, c], -1)], dim=-2)


def ray_yaw(centre: torch.Tensor) -> torch.Tensor:
    """(…, 3) camera-frame points -> (…,) yaw atan2(x, z) of the ray through them."""
    return torch.atan2(centre[..., 0], centre[..., 2])


def allocentric_to_egocentric(R_allo: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """(…, 3, 3) allocentric rotations of boxes at `centre` (…, 3) -> camera-frame rotations."""
    return yaw_matrix(ray_yaw(centre)) @ R_allo


def box_corners(centre: torch.Tensor, size: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    """centre (…, 3), size (…, 3), R (…, 3, 3) -> corners (…, 8, 3) in Omni3D vertex order."""
    local = _HALF_SIGNS.to(size)[(None,) * (size.ndim - 1)] * size[..., None, :]      # (…, 8, 3)
    return local @ R.transpose(-1, -2) + centre[..., None, :]


def nearest_rotation(M: torch.Tensor) -> torch.Tensor:
    """(…, 3, 3) -> the closest proper rotation (polar factor, det +1) in the Frobenius sense."""
    U, _, Vh = torch.linalg.svd(M)
    d = torch.sign(torch.linalg.det(U @ Vh))
    d = torch.where(d == 0, torch.ones_like(d), d)
    U = torch.cat([U[..., :2], U[..., 2:] * d[..., None, None]], dim=-1)
    return U @ Vh


def box_parameters(corners: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Corners (…, 8, 3) in Omni3D vertex order -> centre (…, 3) (their mean), size (…, 3) (edge
    lengths v0→v1, v0→v3, v0→v4) and R (…, 3, 3) (the rotation nearest to the unit edge directions)."""
    centre = corners.mean(dim=-2)
    edges = torch.stack([corners[..., 1, :] - corners[..., 0, :], corners[..., 3, :] - corners[..., 0, :],
                         corners[..., 4, :] - corners[..., 0, :]], dim=-1)             # columns
    size = edges.norm(dim=-2)
    R = nearest_rotation(edges / size.clamp(min=1e-12)[..., None, :])
    return centre, size, R
