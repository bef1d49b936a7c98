"""MoCA3D-Cube's loss (the recipe's `cube_loss:` section), Cube R-CNN's protocol as the reference uses it.

With the ground-truth box (Omni3D `bbox3D_cam`) split into centre, size and rotation
(geometry.rotation.box_parameters), per instance:

* L_center, L_size, L_rotation: mean |Δ| over the 8×3 corner coordinates of a box built from the
  predicted centre / size / allocentric rotation alone, with the ground truth for the other two;
* L_all: the symmetric chamfer distance (mean nearest-corner distance, both ways, metres) between
  the fully predicted box and the ground truth's corners;
* total = mean over instances of scale·e^(−μ)·Σ w·L + μ, μ the predicted uncertainty.

A box is placed with R_ego = R_y(yaw of the ray through *its* centre)·R_allo. The ground truth's
allocentric rotation comes from its own ray, so the substituted ground-truth rotation is exactly
the ground-truth box's; the reference rebuilt it with the predicted ray (docs/differences.md, MoCA3D-Cube), which
tilts the "ground truth" in the centre and size terms by the predicted centre's yaw error.
"""

from __future__ import annotations

import torch
from torch import nn

from ..config.train import CubeLossConfig
from ..geometry.rotation import allocentric_to_egocentric, box_corners, box_parameters


def chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, n, 3), (B, m, 3) -> (B,) mean distance to the nearest point of the other set, summed both ways."""
    d = torch.cdist(a, b)
    return d.min(dim=2).values.mean(dim=1) + d.min(dim=1).values.mean(dim=1)


def corner_l1(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, 8, 3) × 2 -> (B,) mean absolute coordinate difference, vertex by vertex."""
    return (a - b).abs().mean(dim=(1, 2))


class CubeLoss(nn.Module):
    # ground truth beyond a training item's: the camera and the 3D box (samples.h5 fields of these names)
    TARGETS = ("K", "letterbox", "bbox3d_cam")

    def __init__(self, cfg: CubeLossConfig):
        super().__init__()
        self.cfg = cfg

    def forward(self, outputs: dict, batch: dict, epoch: int | None = None, num_epochs: int | None = None) -> dict:
        """`outputs` of MoCA3DCube, `batch` with `bbox3d_cam` (B, 8, 3) -> `total` and the per-term
        means `loss_center`, `loss_size`, `loss_rotation`, `loss_chamfer`, `uncertainty`
        (the trainer's signature; the weights do not change with the epoch)."""
        cfg = self.cfg
        with torch.autocast(outputs["cube_corners_m"].device.type, enabled=False):
            gt = batch["bbox3d_cam"].float()
            gt_c, gt_s, gt_R = box_parameters(gt)
            c, s = outputs["cube_centre_m"].float(), outputs["cube_size_m"].float()
            R_allo = outputs["cube_rotation_allo"].float()
            l_center = corner_l1(box_corners(c, gt_s, gt_R), gt)
            l_size = corner_l1(box_corners(gt_c, s, gt_R), gt)
            l_rotation = corner_l1(box_corners(gt_c, gt_s, allocentric_to_egocentric(R_allo, gt_c)), gt)
            l_all = chamfer(outputs["cube_corners_m"].float(), gt)
            mu = outputs["cube_uncertainty"].float()
            weighted = (cfg.center_weight * l_center + cfg.size_weight * l_size + cfg.rotation_weight * l_rotation
                        + cfg.chamfer_weight * l_all)
            total = (cfg.uncertainty_scale * torch.exp(-mu) * weighted + mu).mean()
        return {"total": total, "loss_center": l_center.mean().detach(), "loss_size": l_size.mean().detach(),
                "loss_rotation": l_rotation.mean().detach(), "loss_chamfer": l_all.mean().detach(),
                "uncertainty": mu.mean().detach()}
