"""The sections of the data stages: `prepare:` (the filter thresholds and how boxes are completed)
and `features:`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional

from ..errors import MocaError

QUALITIES = ("Good", "Moderate", "Poor")


@dataclass
class FilterConfig:
    """The thresholds (Cube R-CNN Base.yaml values in MoCA3D's rule set for the paper recipe)."""

    qualities: list[str]        # quality groups kept ("Good" only in the reference)
    ignore_names: list[str]     # category names dropped (dontcare, ignore, void)
    max_depth_m: float          # drop if center_cam z > this
    max_depth_error: float      # drop if depth_error > this
    truncation_thres: float     # drop if truncation >= this
    visibility_thres: float     # drop if 0 <= visibility <= this
    min_height_frac: float      # drop if tight-box height <= this · H
    max_height_frac: float      # drop if tight-box height >= this · H
    min_area_px: float          # keep if the tight box covers at least this many px² in the paper's 512 frame

    def check(self, source: str) -> None:
        bad = [q for q in self.qualities if q not in QUALITIES]
        if bad or not self.qualities:
            raise MocaError(f"{source}: 'prepare.qualities' must list some of {', '.join(QUALITIES)}, "
                            f"got {self.qualities}")


@dataclass
class PrepareConfig(FilterConfig):
    """The recipe's `prepare:` section: the filter thresholds (required) and how to complete boxes."""

    box_fill: Literal["none", "projected", "sam2"]
    sam2_checkpoint: Optional[str]
    device: Optional[str]
    splits: list[str]
    # true: a file_path whose symlinks lead out of --images-root is refused too (a root others can write to);
    # false: symlinks inside the root are followed wherever they point (Omni3D's datasets/ set-up)
    confine_symlinks: bool

# The backbone families model/backbone_families.py registers (named here, below torch, for the recipe's check;
# a test keeps the two equal).
BackboneFamilyName = Literal["dinov3"]
DEFAULT_BACKBONE_FAMILY = "dinov3"


@dataclass
class FeaturesConfig:
    """The recipe's `features:` section. The images are letterboxed to the prepared artifact's side (the
    recipe's model.input_size when it was prepared), so the features and the targets share one frame."""

    # None: 1 on CPU (batching gives nothing on a few cores), 16 on CUDA.
    batch_size: Optional[int]
    num_workers: int
    dtype: Literal["auto", "bf16", "fp16", "fp32"]
    compression: Literal["none", "lzf", "gzip"]
    skip_bad_images: bool
    device: Optional[str]
    # model/backbone_families.py: which checkpoints --backbone may be, the layer read, the normalisation
    backbone_family: BackboneFamilyName = DEFAULT_BACKBONE_FAMILY
