"""The one input contract of the Predictor, `moca3d predict` and `moca3d serve`: what an image, its boxes
and its intrinsics may be, and what becomes of each. The three entry points call these functions, so a
picture or a box is taken, clipped or refused alike wherever it comes in.

- Image: a path (read as displayed, data/images.py), a PIL image (converted to RGB: PIL knows its
  mode, so no `color=` is needed), or an array: gray (H, W) or (H, W, 1), colour (H, W, 3), or with
  alpha (H, W, 4); uint8, uint16, or float in [0, 1]. A colour array says its channel order
  (`color="rgb"` or `"bgr"`): a BGR picture taken as RGB still "works" and moves the corners. Any
  other pixel type or range (a float picture in 0..255, negative floats) is refused with one line
  naming the dtype and the range found: taken as it is, it would be another picture.
- Boxes: (N, 4) x1, y1, x2, y2 in original pixels; N may be 0 (a detector's empty frame: no results,
  not an error). Each must be finite with x1 < x2 and y1 < y2. A box that runs past the image's edge
  is clipped to it and flagged `clipped` (detectors overshoot the border by a pixel or so); one that
  lies wholly outside is dropped and counted (`dropped_outside`).
- K: `check_K`, a 3x3 pinhole matrix for this image's size.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import MocaError
from .geometry.camera import intrinsics_fault

COLORS = ("rgb", "bgr")
# Half an 8-bit level: a float picture this far outside [0, 1] (a resize's overshoot) still rounds into it.
FLOAT_SLACK = 0.5 / 255.0


def _to_uint8(a: np.ndarray, what: str) -> np.ndarray:
    """uint8 as it is; uint16 scaled (65535 -> 255); float in [0, 1] scaled; anything else a MocaError."""
    if a.dtype == np.uint8:
        return a
    if a.dtype == np.uint16:
        return (a.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    if not np.issubdtype(a.dtype, np.floating):
        raise MocaError(f"{what}: pixel type {a.dtype} not supported (use uint8, uint16 or float in [0, 1])")
    if not np.isfinite(a).all():
        raise MocaError(f"{what}: the float image holds NaN or infinite pixels")
    lo, hi = float(a.min()), float(a.max())
    if lo < -FLOAT_SLACK or hi > 1.0 + FLOAT_SLACK:
        hint = "divide by 255, or pass it as uint8" if hi <= 255.0 + FLOAT_SLACK and lo >= -FLOAT_SLACK else \
            "scale it to [0, 1], or pass uint8"
        raise MocaError(f"{what}: {a.dtype} pixels range {lo:g} .. {hi:g}; a float image must lie in [0, 1] "
                        f"({hint})")
    return (np.clip(a, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def as_rgb8(array, what: str = "image") -> np.ndarray:
    """Gray (H, W), (H, W, 1), RGB or RGBA; uint8, uint16 or float in [0, 1] -> (H, W, 3) uint8, channels
    as given (the caller turns BGR around)."""
    a = np.asarray(array)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in (1, 3, 4) or a.shape[0] < 1 or a.shape[1] < 1:
        raise MocaError(f"{what}: expected an H x W, H x W x 3 (RGB) or H x W x 4 (RGBA) array, got shape {a.shape}")
    a = a[..., :3] if a.shape[2] == 4 else a     # the colour under the alpha is what the picture shows
    a = _to_uint8(a, what)
    return np.ascontiguousarray(np.broadcast_to(a, a.shape[:2] + (3,)))


def _is_pil(image) -> bool:
    return type(image).__module__.startswith("PIL.") and hasattr(image, "convert") and hasattr(image, "mode")


def image_rgb8(image, what: str, color: str | None = None) -> np.ndarray:
    """A PIL image or an array -> (H, W, 3) uint8 RGB, by the contract above (`what` names it in errors)."""
    if color is not None and color not in COLORS:
        raise MocaError(f"{what}: color={color!r}: use 'rgb' or 'bgr'")
    if _is_pil(image):
        if color == "bgr":
            raise MocaError(f"{what}: a PIL image is RGB; color='bgr' applies to arrays only")
        return as_rgb8(np.asarray(image.convert("RGB")), what)
    rgb = as_rgb8(image, what)
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] >= 3:
        if color is None:
            raise MocaError(f"{what}: a colour array needs color='rgb' or color='bgr' (say which order its "
                            f"channels are in; OpenCV's imread gives BGR, PIL and most other readers RGB)")
        if color == "bgr":
            rgb = np.ascontiguousarray(rgb[..., ::-1])
    return rgb


@dataclass(frozen=True)
class Boxes:
    """One image's boxes after the contract: those kept (clipped to the image), where each came from."""

    boxes_px: np.ndarray          # (M, 4) x1, y1, x2, y2 inside the image
    index: np.ndarray             # (M,) int: each kept box's position among the boxes given
    clipped: np.ndarray           # (M,) bool: the box ran past the image's edge and was clipped to it
    dropped_outside: int          # boxes given that lie wholly outside the image (no result)

    def __len__(self) -> int:
        return len(self.boxes_px)


def _box_text(box) -> str:
    return ",".join(f"{v:g}" for v in box)


def image_boxes(boxes, width: int, height: int, what: str = "boxes") -> Boxes:
    """(N, 4) boxes for a width x height image -> `Boxes`; a malformed box is a MocaError naming it."""
    out = np.asarray([] if boxes is None else boxes, dtype=np.float64)
    if out.size == 0:
        out = out.reshape(0, 4)
    if out.ndim > 2 or out.shape[-1] != 4:
        raise MocaError(f"{what}: expected an (N, 4) array of x1,y1,x2,y2, got shape {out.shape}")
    out = out.reshape(-1, 4)
    for i, box in enumerate(out):
        if not np.isfinite(box).all():
            raise MocaError(f"{what}: box {i} ({_box_text(box)}): coordinates must be finite")
        if box[2] <= box[0] or box[3] <= box[1]:
            raise MocaError(f"{what}: box {i} ({_box_text(box)}): empty; need x1 < x2 and y1 < y2 "
                            f"(pixels, x1,y1 top-left)")
    inside = np.clip(out, 0.0, [width, height, width, height])
    kept = (inside[:, 2] > inside[:, 0]) & (inside[:, 3] > inside[:, 1])
    clipped = (inside != out).any(axis=1)
    return Boxes(inside[kept], np.flatnonzero(kept), clipped[kept], int((~kept).sum()))


def check_K(K, width: int, height: int, what: str = "K") -> np.ndarray:
    """A pinhole camera of a width x height image (geometry.camera.intrinsics_fault), else a MocaError saying
    what is wrong: the one K rule of the three entry points."""
    fault = intrinsics_fault(K, width, height)
    if fault is not None:
        raise MocaError(f"{what}: {fault}")
    return np.asarray(K, dtype=np.float64)
