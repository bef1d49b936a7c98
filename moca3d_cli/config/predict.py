"""The `predict:` section."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional


@dataclass
class PredictConfig:
    """The `predict:` recipe section (every key overridable as predict.KEY=VALUE)."""

    device: Optional[str]   # None: CUDA when available
    dtype: str   # backbone compute dtype, as `cache-features` (auto, fp32, bf16, fp16)
    batch_size: int   # images per backbone pass
    decode_workers: int   # many images: threads decoding the next pictures while the network runs
    heatmaps: bool   # one image: write heatmaps.png
    control: bool   # one image: write control/ (edge and depth maps for generation pipelines)
    control_thickness_px: int
    overlays: bool   # many images: overlays/<image>.png (videos: overlay.mp4)
    free_corners: bool   # overlays: also the network's 8 free corners with their indices (else the cuboid only)
    min_score: float   # detections: keep score >= min_score
    categories: list   # detections: keep these category_id (empty: all)
    ignore_exif: bool   # read pictures in stored orientation (boxes refer to the stored pixels)
    max_side_px: int   # longer pictures are decoded reduced (1/2, 1/4, 1/8): a batch of them fits
    max_pixels: int   # a picture whose header declares more is decoded reduced (JPEG) or refused, never decoded
    max_file_mb: float   # a bigger picture file is refused before it is read
    head_memory_mb: float   # the head's working-memory budget: it sets how many boxes go through it at once
    max_boxes_per_image: int   # detections beyond this for one picture: the highest-scoring kept, with a line
    min_box_area_px: Optional[float]   # warn below this area in the 512 frame; None: the recipe's prepare.min_area_px
