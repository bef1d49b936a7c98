"""The MoCA3D network, its direct-regression ablation, the MoCA3D-Cube adapter, checkpoints and RoI-Align.

The backbones (DINOv3, SAM2) live in their own modules and are not imported here.
"""

from .checkpoint import has_cube_head, infer_config, load_cube_model, load_model, read_metadata, save_checkpoint, unwrap
from .cube import MoCA3DCube
from .moca3d import MoCA3D, build_model
from .roi_align import roi_align

__all__ = ["MoCA3D", "build_model", "load_model", "save_checkpoint", "read_metadata",
           "infer_config", "unwrap", "roi_align", "MoCA3DCube", "load_cube_model", "has_cube_head"]
