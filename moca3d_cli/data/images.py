"""Image -> backbone input: decode, letterbox to 512, normalise with the backbone family's mean and std.

Shared by `cache-features` and `predict`, so cached features and live predictions see the same pixels.
Two readers: `load_image_rgb` decodes as stored (Omni3D annotations refer to the stored pixels), and
`read_photo` decodes as people see the picture (EXIF orientation applied, any colour mode converted,
very large pictures decoded reduced) for `predict`, whose boxes are drawn on the displayed image.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import torch

from ..console import log
from ..errors import MocaError
from ..geometry import Letterbox, letterbox, letterbox_image

LETTERBOX_RULE = ("scale = size/max(W,H); new = round-half-even(W*scale, H*scale); cv2 INTER_CUBIC up, INTER_AREA "
                  "down; centred black (0,0,0) RGB padding, odd pixel right/bottom; then /255 and ImageNet mean/std")


def load_image_rgb(path: str | Path) -> np.ndarray:
    """HxWx3 uint8 RGB, exactly as stored: EXIF orientation is ignored (Omni3D sizes refer to the stored pixels)."""
    path = Path(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise MocaError(f"{path}: cannot read image ({exc.strerror or exc})") from None
    image = cv2.imdecode(data, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION) if data.size else None
    if image is None:
        raise MocaError(f"{path}: not a decodable image (corrupt or unsupported format)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


@dataclass(frozen=True)
class Photo:
    """A picture for `predict`: `rgb` (h, w, 3) uint8 holds the displayed picture at `scale` times its
    full size `width` x `height` (scale < 1 only for pictures over the size limit): boxes and corners are
    in full-size pixels, and the letterbox of the full size is made from `rgb` all the same."""

    rgb: np.ndarray
    width: int
    height: int
    scale: float = 1.0

    def letterbox_of_pixels(self, lb: Letterbox) -> Letterbox:
        """The full-size letterbox `lb` with `rgb`'s own size: the same frame in the 512 input, filled from `rgb`."""
        if self.rgb.shape[:2] == (lb.height, lb.width):
            return lb
        h, w = self.rgb.shape[:2]
        return replace(lb, width=w, height=h, scale=lb.new_w / w)


# OpenCV decodes JPEGs at 1/2, 1/4, 1/8 scale directly (DCT scaling), never holding the full-size pixels.
_REDUCED = ((2, cv2.IMREAD_REDUCED_COLOR_2), (4, cv2.IMREAD_REDUCED_COLOR_4), (8, cv2.IMREAD_REDUCED_COLOR_8))
_HEADER_LOCK = threading.Lock()     # Pillow's bomb limit is a module global, lifted only around a header read


@dataclass(frozen=True)
class ReadLimits:
    """What a picture may claim before a byte of it is decoded (the recipe's predict.max_pixels and
    predict.max_file_mb): memory follows these, never the file. 0: no limit (callers that trust their files)."""

    max_pixels: int = 0           # decoded pixels; a JPEG past it is decoded at 1/2 .. 1/8, anything else refused
    max_file_bytes: int = 0       # the file is not read past this size

    def check(self) -> "ReadLimits":
        for name, value in (("predict.max_pixels", self.max_pixels), ("predict.max_file_mb", self.max_file_bytes)):
            if value < 0:
                raise MocaError(f"{name}={value}: must be 0 (no limit) or positive")
        return self


def header_size(path) -> tuple[int, int, str] | None:
    """(width, height, format) as stored, from the header of a file path or object only (Pillow opens
    lazily), or None.

    Pillow's decompression-bomb check raises on headers past ~179 MP before telling the size; the
    size is what the limits here judge, so the check is lifted for this read (nothing is decoded).
    """
    from PIL import Image

    with _HEADER_LOCK:
        limit, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None
        try:
            with Image.open(path) as im:
                return im.size[0], im.size[1], str(im.format)
        except Exception:       # any format Pillow does not know
            return None
        finally:
            Image.MAX_IMAGE_PIXELS = limit


def _reduction(path: Path, stored: tuple[int, int, str], max_side_px: int | None, limits: ReadLimits) -> int:
    """The JPEG reduction (1, 2, 4 or 8) that brings the picture within `max_side_px` and the pixel limit;
    a picture past the pixel limit that cannot be decoded reduced is refused here, naming its size."""
    w, h, fmt = stored

    def pixels_ok(f: int) -> bool:
        return not limits.max_pixels or (w / f) * (h / f) <= limits.max_pixels

    def side_ok(f: int) -> bool:
        return not max_side_px or max(w, h) / f <= max_side_px

    if pixels_ok(1) and side_ok(1):
        return 1
    # Only a JPEG decodes reduced without the full-size pixels; other formats must fit whole.
    if fmt == "JPEG" or pixels_ok(1):
        fit = [f for f, _ in _REDUCED if pixels_ok(f) and side_ok(f)] or [f for f, _ in _REDUCED if pixels_ok(f)]
        if fit:
            if not pixels_ok(1):
                log(f"predict: {path}: {w}x{h} pixels ({w * h / 1e6:.0f} MP) is over predict.max_pixels="
                    f"{limits.max_pixels}; decoded at 1/{fit[0]}")
            return fit[0]
    raise MocaError(f"{path}: {w}x{h} pixels ({w * h / 1e6:.0f} MP) exceeds predict.max_pixels="
                    f"{limits.max_pixels} ({limits.max_pixels / 1e6:.0f} MP); scale the picture down first"
                    + (" (even 1/8 of it is too large)" if fmt == "JPEG" else ""))


def read_photo(path: str | Path, apply_exif: bool = True, max_side_px: int | None = None,
               limits: ReadLimits | None = None) -> Photo:
    """A user's picture as displayed: EXIF orientation applied (unless `apply_exif` is False), any mode -> RGB.

    OpenCV's IMREAD_COLOR (the decoder `cache-features` uses, so an upright picture gives the same
    pixels) applies the EXIF orientation and turns gray, RGBA, 16-bit and CMYK into 8-bit colour. A
    picture whose longer side exceeds `max_side_px` is decoded reduced (1/2, 1/4 or 1/8), since the
    network sees 512 pixels anyway; boxes and corners stay in full-size pixels. With `limits`, the
    file's size and its header's dimensions are checked before it is read (see `ReadLimits`).
    """
    path = Path(path)
    limits = limits or ReadLimits()
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise MocaError(f"{path}: cannot read image ({exc.strerror or exc})") from None
    if limits.max_file_bytes and size > limits.max_file_bytes:
        raise MocaError(f"{path}: {size / 2 ** 20:.0f} MB exceeds predict.max_file_mb="
                        f"{limits.max_file_bytes / 2 ** 20:g}; not read")
    flags = cv2.IMREAD_COLOR if apply_exif else cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    stored = header_size(path) if (max_side_px or limits.max_pixels) else None
    if stored is None and limits.max_pixels:
        raise MocaError(f"{path}: not a decodable image (no size in its header: corrupt or unsupported format)")
    factor = _reduction(path, stored, max_side_px, limits) if stored is not None else 1
    if factor > 1:
        flags = (flags & ~cv2.IMREAD_COLOR) | dict(_REDUCED)[factor]
    image = _decode(path, flags)
    h, w = image.shape[:2]
    if stored is None or (factor == 1 and not (max_side_px and max(h, w) > max_side_px)):
        return Photo(image, w, h)
    # The decoded picture is upright; it is turned from the stored one when their aspects disagree.
    turned = (w > h) != (stored[0] > stored[1])
    width, height = (stored[1], stored[0]) if turned else stored[:2]
    if max_side_px and max(h, w) > max_side_px:
        s = max_side_px / max(h, w)
        image = cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    return Photo(image, width, height, image.shape[1] / width)


def _decode(path: Path, flags: int) -> np.ndarray:
    """(h, w, 3) uint8 RGB, or a MocaError naming the file (OpenCV's own errors included)."""
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise MocaError(f"{path}: cannot read image ({exc.strerror or exc})") from None
    try:
        image = cv2.imdecode(data, flags) if data.size else None
    except cv2.error as exc:
        raise MocaError(f"{path}: not a decodable image ({str(exc).strip().splitlines()[-1][:120]})") from None
    del data
    if image is None:
        raise MocaError(f"{path}: not a decodable image (corrupt or unsupported format)")
    cv2.cvtColor(image, cv2.COLOR_BGR2RGB, dst=image)       # in place: no second full-size copy
    return image


def normalise_pixels(pixels_u8: torch.Tensor, family) -> torch.Tensor:
    """(..., 3, H, W) uint8 -> float32: /255, then `family`'s mean and std (model/backbone_families.py)."""
    m = torch.tensor(family.mean, dtype=torch.float32).view(3, 1, 1)
    s = torch.tensor(family.std, dtype=torch.float32).view(3, 1, 1)
    return pixels_u8.float().div_(255.0).sub_(m).div_(s)


def to_model_input(image_rgb: np.ndarray, lb: Letterbox, family) -> torch.Tensor:
    """(3, size, size) float32: the letterboxed image normalised for the backbone `family` (padding becomes
    -mean/std)."""
    return normalise_pixels(torch.from_numpy(letterbox_image(image_rgb, lb)).permute(2, 0, 1), family)


class LetterboxedImages(torch.utils.data.Dataset):
    """Index -> (index, (3, size, size) input or None, error message); a bad image never stops a DataLoader.

    `widths`/`heights` are the sizes the annotations were made for: a decoded image of another size
    is reported, because every target was letterboxed with the recorded size. `family`: the backbone's
    (its mean and std).
    """

    def __init__(self, paths: list[Path], widths: np.ndarray, heights: np.ndarray, size: int, family):
        self.paths, self.widths, self.heights, self.size, self.family = paths, widths, heights, size, family

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, index: int):
        path = self.paths[index]
        try:
            image = load_image_rgb(path)
            w, h = int(self.widths[index]), int(self.heights[index])
            if image.shape[1] != w or image.shape[0] != h:
                raise MocaError(f"{path}: decoded size {image.shape[1]}x{image.shape[0]} differs from the "
                                f"annotation's width x height {w}x{h}")
            return index, to_model_input(image, letterbox(w, h, self.size), self.family), ""
        except MocaError as exc:
            return index, None, str(exc)


def collate_images(items):
    """-> (indices of good images, (B, 3, size, size) or None, {index: error} of bad ones)."""
    good = [i for i, x, _ in items if x is not None]
    pixels = torch.stack([x for _, x, _ in items if x is not None]) if good else None
    return good, pixels, {i: msg for i, x, msg in items if x is None}


def worker_init(_):
    # The main process owns the cores for the forward pass; decoding needs one thread per worker.
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
