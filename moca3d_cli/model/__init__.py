"""The MoCA3D network, its direct-regression ablation, the MoCA3D-Cube adapter, their losses, the
post-processor of their outputs, checkpoints and RoI-Align (DETR's models/: `build_model`, `build_criterion`,
`postprocess`).

The backbones (DINOv3, SAM2) live in their own modules and are not imported here.
"""

from ..config.train import CubeLossConfig, LossConfig
from .checkpoint import (
    has_cube_head,
    infer_config,
    load_cube_model,
    load_model,
    load_network,
    read_metadata,
    save_checkpoint,
    unwrap,
)
from .cube import MoCA3DCube
from .cube_loss import CubeLoss
from .losses import MoCA3DLoss
from .moca3d import MoCA3D, build_model
from .postprocess import postprocess
from .roi_align import roi_align


def build_criterion(model, loss: LossConfig, cube_loss: CubeLossConfig) -> MoCA3DLoss | CubeLoss:
    """The loss for this network (the recipe's `loss:` and `cube_loss:` sections): MoCA3D-Cube's box loss, or
    MoCA3D's corner and depth losses in its letterbox frame."""
    net = unwrap(model)
    return CubeLoss(cube_loss) if isinstance(net, MoCA3DCube) else MoCA3DLoss(loss, net.config.input_size)


__all__ = ["MoCA3D", "build_model", "build_criterion", "postprocess", "load_model", "load_network",
           "save_checkpoint", "read_metadata", "infer_config", "unwrap", "roi_align", "MoCA3DCube",
           "load_cube_model", "has_cube_head"]
