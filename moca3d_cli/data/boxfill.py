"""SAM2 box completion: a tight 2D box for annotations without `bbox2D_tight`.

The prompt is the box of the projected 3D corners (amodal); SAM2 segments inside it and the mask's
extent becomes the box, as the reference's `fill_missing_bbox2d_sam2.py` does.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..artifacts import cached_sha256


def mask_boxes(masks: np.ndarray, inclusive_end: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(N, H, W) bool -> boxes (N, 4) float64 x1,y1,x2,y2 and ok (N,) bool.

    x1/x2 are the min/max column index of the true pixels and y1/y2 the min/max row index:
    inclusive pixel indices as the reference writes them, so a mask one pixel wide has x2 == x1.
    This differs from Omni3D's continuous boxes, where that pixel spans [x1, x1 + 1];
    `inclusive_end=False` adds 1 to x2/y2 to give that form. A box is rejected (ok False, NaN row)
    when the mask is empty or its inclusive width or height is < 1 px, as in the reference.
    """
    masks = np.asarray(masks, dtype=bool)
    boxes = np.full((masks.shape[0], 4), np.nan)
    cols, rows = masks.any(axis=1), masks.any(axis=2)  # (N, W), (N, H)
    nonempty = cols.any(axis=1)
    width = masks.shape[2]
    height = masks.shape[1]
    x1 = cols.argmax(axis=1)
    x2 = width - 1 - cols[:, ::-1].argmax(axis=1)
    y1 = rows.argmax(axis=1)
    y2 = height - 1 - rows[:, ::-1].argmax(axis=1)
    ok = nonempty & (x2 - x1 >= 1) & (y2 - y1 >= 1)
    end = 0 if inclusive_end else 1
    boxes[ok] = np.stack([x1, y1, x2 + end, y2 + end], axis=1)[ok]
    return boxes, ok


class Sam2BoxFiller:
    """Tight boxes from SAM2 masks, one encoder pass per image and one decoder batch for its prompts.

    `checkpoint_path`: an original `sam2.1_hiera_*.pt` or a Hugging Face SAM2 folder;
    `config_path`: the config YAML of an original checkpoint whose architecture is none of the released
    sizes, when it is not `<stem>.yaml` beside it. `checkpoint_sha256` is recorded for provenance.
    """

    def __init__(self, checkpoint_path, device=None, config_path=None, dynamic_multimask: bool | None = None,
                 inclusive_end: bool = True):
        from ..model.sam2 import load_sam2

        self.checkpoint_path = Path(checkpoint_path)
        self.predictor = load_sam2(self.checkpoint_path, device=device, config_path=config_path,
                                   dynamic_multimask=dynamic_multimask)
        weights = self.checkpoint_path / "model.safetensors" if self.checkpoint_path.is_dir() else self.checkpoint_path
        self.checkpoint_sha256 = cached_sha256(weights)
        self.inclusive_end = inclusive_end

    def boxes(self, image_rgb: np.ndarray, prompts_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """image (H, W, 3) uint8 RGB, prompts (N, 4) x1,y1,x2,y2 px -> boxes (N, 4) float64, ok (N,)."""
        prompts_px = np.asarray(prompts_px, dtype=np.float64).reshape(-1, 4)
        if len(prompts_px) == 0:
            return np.zeros((0, 4)), np.zeros(0, dtype=bool)
        result = self.predictor(image_rgb, prompts_px)
        return mask_boxes(result.masks.numpy(), self.inclusive_end)
