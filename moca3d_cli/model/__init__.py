"""The MoCA3D network, its direct-regression ablation, checkpoints and RoI-Align.

The backbones (DINOv3, SAM2) live in their own modules and are not imported here.
"""

from .checkpoint import infer_config, load_model, read_metadata, save_checkpoint, unwrap
from .config import MoCA3DConfig
from .moca3d import MoCA3D, build_model
from .roi_align import roi_align

__all__ = ["MoCA3D", "MoCA3DConfig", "build_model", "load_model", "save_checkpoint", "read_metadata",
           "infer_config", "unwrap", "roi_align"]
