"""Image -> backbone input: decode as stored, letterbox to 512, ImageNet-normalise.

Shared by `cache-features` and `predict`, so cached features and live predictions see the same pixels.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from ..errors import MocaError
from ..geometry import Letterbox, letterbox, letterbox_image

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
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


def to_model_input(image_rgb: np.ndarray, lb: Letterbox, mean=IMAGENET_MEAN, std=IMAGENET_STD) -> torch.Tensor:
    """(3, size, size) float32: the letterboxed image, /255, normalised (padding becomes -mean/std)."""
    boxed = letterbox_image(image_rgb, lb)
    x = torch.from_numpy(boxed).permute(2, 0, 1).float().div_(255.0)
    m = torch.tensor(mean, dtype=torch.float32).view(3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32).view(3, 1, 1)
    return x.sub_(m).div_(s)


class LetterboxedImages(torch.utils.data.Dataset):
    """Index -> (index, (3, size, size) input or None, error message); a bad image never stops a DataLoader.

    `widths`/`heights` are the sizes the annotations were made for: a decoded image of another size
    is reported, because every target was letterboxed with the recorded size.
    """

    def __init__(self, paths: list[Path], widths: np.ndarray, heights: np.ndarray, size: int):
        self.paths, self.widths, self.heights, self.size = paths, widths, heights, size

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
            return index, to_model_input(image, letterbox(w, h, self.size)), ""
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
