"""The letterbox: longest side resized to `size` (the recipe's `model.input_size`, 512 in the paper),
centred zero padding, odd pixel right/bottom.

scale = size / max(W, H); new_w, new_h = round-half-to-even(W·scale), (H·scale) (at least 1);
pad_left = (size - new_w) // 2, pad_top = (size - new_h) // 2. Always padded to size×size — also
when max(W, H) == size, where the reference returns the image unpadded.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# The paper's letterbox side. Whatever `model.input_size` a model runs at, pixel measures that compare across
# models are taken in this frame: the `*_px512` metrics and prepare's min_area_px.
PAPER_FRAME_PX = 512


@dataclass(frozen=True)
class Letterbox:
    width: int          # original image size, pixels
    height: int
    scale: float        # original px -> letterbox px
    new_w: int
    new_h: int
    pad_left: int
    pad_top: int
    size: int           # the square frame's side, pixels

    def to_letterbox_px(self, uv_px: np.ndarray) -> np.ndarray:
        """Original-image pixels (…, 2) -> letterbox pixels."""
        return (np.asarray(uv_px, dtype=np.float64) * self.scale
                + np.array([self.pad_left, self.pad_top], dtype=np.float64))

    def from_letterbox_px(self, uv_lb: np.ndarray) -> np.ndarray:
        """Letterbox pixels (…, 2) -> original-image pixels."""
        return ((np.asarray(uv_lb, dtype=np.float64) - np.array([self.pad_left, self.pad_top], dtype=np.float64))
                / self.scale)

    def to_norm(self, uv_px: np.ndarray) -> np.ndarray:
        """Original-image pixels -> [0, 1] of the letterbox frame."""
        return self.to_letterbox_px(uv_px) / self.size

    def from_norm(self, uv_norm: np.ndarray) -> np.ndarray:
        return self.from_letterbox_px(np.asarray(uv_norm, dtype=np.float64) * self.size)

    @property
    def row(self) -> np.ndarray:
        """(4,) float64 (scale, pad_left, pad_top, 0): this letterbox as samples.h5 stores one per annotation."""
        return np.array([self.scale, self.pad_left, self.pad_top, 0.0])

    def padding_mask(self) -> np.ndarray:
        """(size, size) bool, True = padding."""
        mask = np.ones((self.size, self.size), dtype=bool)
        mask[self.pad_top:self.pad_top + self.new_h, self.pad_left:self.pad_left + self.new_w] = False
        return mask


def letterbox(width: int, height: int, size: int) -> Letterbox:
    width, height = int(width), int(height)
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    scale = size / max(width, height)
    new_w = max(1, int(round(width * scale)))   # Python round: half to even, as the reference
    new_h = max(1, int(round(height * scale)))
    return Letterbox(width, height, scale, new_w, new_h, (size - new_w) // 2, (size - new_h) // 2, size)


def from_letterbox_rows(uv_lb: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Letterbox pixels (N, …, 2) -> original-image pixels, each of the N with its own letterbox `rows` (N, 4)
    (scale, pad_left, pad_top, ·) as samples.h5 stores them: `Letterbox.from_letterbox_px` row by row."""
    lb = np.asarray(rows, dtype=np.float64)
    uv = np.asarray(uv_lb, dtype=np.float64)
    shape = (len(lb),) + (1,) * (uv.ndim - 2)
    return (uv - lb[:, 1:3].reshape(*shape, 2)) / lb[:, 0].reshape(*shape, 1)


def to_letterbox_rows(uv_px: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """The inverse of `from_letterbox_rows`: original-image pixels (N, …, 2) -> letterbox pixels."""
    lb = np.asarray(rows, dtype=np.float64)
    uv = np.asarray(uv_px, dtype=np.float64)
    shape = (len(lb),) + (1,) * (uv.ndim - 2)
    return uv * lb[:, 0].reshape(*shape, 1) + lb[:, 1:3].reshape(*shape, 2)


def letterbox_arrays(width: np.ndarray, height: np.ndarray, size: int):
    """Vectorised `letterbox` for many images: (scale, new_w, new_h, pad_left, pad_top) arrays.

    np.rint rounds half to even, like Python's round.
    """
    width = np.asarray(width, dtype=np.float64)
    height = np.asarray(height, dtype=np.float64)
    scale = size / np.maximum(width, height)
    new_w = np.maximum(1, np.rint(width * scale)).astype(np.int64)
    new_h = np.maximum(1, np.rint(height * scale)).astype(np.int64)
    return scale, new_w, new_h, (size - new_w) // 2, (size - new_h) // 2


def padding_masks(pad_left: np.ndarray, pad_top: np.ndarray, new_w: np.ndarray, new_h: np.ndarray,
                  size: int) -> np.ndarray:
    """(B, size, size) bool padding masks from per-sample letterbox numbers (numpy or torch-convertible)."""
    idx = np.arange(size)
    pl, pt = np.asarray(pad_left).reshape(-1, 1), np.asarray(pad_top).reshape(-1, 1)
    nw, nh = np.asarray(new_w).reshape(-1, 1), np.asarray(new_h).reshape(-1, 1)
    cols = (idx >= pl) & (idx < pl + nw)          # (B, size) valid columns
    rows = (idx >= pt) & (idx < pt + nh)
    return ~(rows[:, :, None] & cols[:, None, :])


def letterbox_image(image: np.ndarray, lb: Letterbox) -> np.ndarray:
    """Resize an HxWxC uint8 image into the letterbox (cubic up, area down) with black padding."""
    if image.shape[0] != lb.height or image.shape[1] != lb.width:
        raise ValueError(f"image is {image.shape[1]}x{image.shape[0]}, letterbox expects {lb.width}x{lb.height}")
    interp = cv2.INTER_CUBIC if lb.scale > 1 else cv2.INTER_AREA
    resized = cv2.resize(image, (lb.new_w, lb.new_h), interpolation=interp)
    out = np.zeros((lb.size, lb.size) + image.shape[2:], dtype=image.dtype)
    out[lb.pad_top:lb.pad_top + lb.new_h, lb.pad_left:lb.pad_left + lb.new_w] = resized
    return out
