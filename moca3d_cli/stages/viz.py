"""`moca3d viz`: one prepared sample as a picture, to check what training and evaluation will see.

Left: the original image with the tight box (and where it came from), the GT cuboid drawn from
`bbox3D_cam`'s topology and the canonical corner indices. Right: the 512 letterbox the network
sees (padding tinted), with the normalised targets `corners_norm` and `box_norm` drawn as stored —
if the two panels disagree, the letterbox arithmetic is wrong.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .. import draw
from ..artifacts import write_atomic
from ..console import log
from ..data.images import load_image_rgb
from ..data.samples import SAMPLES_FILE, read_samples
from ..errors import MocaError
from ..geometry import letterbox, letterbox_image

PANEL_PX = 768   # longer side of the original-image panel


def sample_picture(image_rgb: np.ndarray, corners_norm: np.ndarray, box_norm: np.ndarray, depth_m: np.ndarray,
                   corner_order: np.ndarray, caption: list[str], size: int) -> np.ndarray:
    """The two-panel picture of one sample (see the module docstring)."""
    H, W = image_rgb.shape[:2]
    lb = letterbox(W, H, size)
    vertex_to_corner = np.argsort(corner_order)          # corner_order[c] is the Omni3D vertex of corner c
    rgb = draw.color(0)

    d = PANEL_PX / max(W, H)
    left = cv2.resize(image_rgb, (max(1, round(W * d)), max(1, round(H * d))),
                      interpolation=cv2.INTER_AREA if d < 1 else cv2.INTER_CUBIC)
    corners = lb.from_norm(corners_norm) * d
    box = lb.from_norm(box_norm.reshape(2, 2)).reshape(4) * d
    draw.draw_box(left, box, (235, 235, 235), 2)
    draw.draw_cuboid(left, corners, vertex_to_corner, depth_m, rgb, 2)
    draw.draw_corner_labels(left, corners, rgb, scale=0.5)

    right = letterbox_image(image_rgb, lb)
    draw.shade_padding(right, lb.padding_mask())
    corners512, box512 = corners_norm * size, box_norm * size
    draw.draw_box(right, box512, (235, 235, 235), 1)
    draw.draw_cuboid(right, corners512, vertex_to_corner, depth_m, rgb, 1)
    draw.draw_corner_labels(right, corners512, rgb, scale=0.4)

    body = draw.hstack([left, right])
    line_h = 20
    out = np.full((line_h * len(caption) + 10 + body.shape[0], body.shape[1], 3), 24, dtype=np.uint8)
    for i, text in enumerate(caption):
        draw.draw_text(out, text, (8, line_h * (i + 1)), (235, 235, 235), 0.5)
    out[-body.shape[0]:] = body
    return out


def run_viz(prepared: Path, ann_id: int, out: Path) -> Path:
    """Write the picture of annotation `ann_id` of a prepared artifact to `out` (PNG)."""
    prepared, out = Path(prepared), Path(out)
    samples = read_samples(prepared)
    rows = np.flatnonzero(samples.ann_id == ann_id)
    if not len(rows):
        raise MocaError(f"{prepared / SAMPLES_FILE}: no sample with ann_id {ann_id} (it was dropped by prepare — "
                        f"see report.json for the reasons — or is not in the input); "
                        f"kept ids run from {samples.ann_id.min()} to {samples.ann_id.max()}")
    r = int(rows[0])
    path = samples.image_path(r)
    image = load_image_rgb(path)
    i = samples.image_index[r]
    W, H = int(samples.width[i]), int(samples.height[i])
    if image.shape[:2] != (H, W):
        raise MocaError(f"{path}: image is {image.shape[1]}x{image.shape[0]}, {prepared / SAMPLES_FILE} says {W}x{H}")
    lb = letterbox(W, H, samples.letterbox_px)
    depth = samples.depth_m[r]
    caption = [f"ann {ann_id} | {samples.dataset[r]} {samples.split[r]} | {samples.file_path[i]} ({W}x{H})",
               f"box {np.round(samples.box_px[r], 1).tolist()} ({samples.box_source[r]}) | depth "
               f"{depth.min():.2f}-{depth.max():.2f} m | letterbox scale {lb.scale:.4f}, "
               f"pad left {lb.pad_left} top {lb.pad_top}"]
    picture = sample_picture(image, samples.corners_norm[r].astype(np.float64), samples.box_norm[r].astype(np.float64),
                             depth, samples.corner_order[r], caption, samples.letterbox_px)
    out.parent.mkdir(parents=True, exist_ok=True)
    ok, png = cv2.imencode(".png", np.ascontiguousarray(picture[..., ::-1]))
    if not ok:
        raise MocaError(f"{out}: cannot encode the picture as PNG")
    write_atomic(out, png.tobytes())
    log(f"viz: ann {ann_id} -> {out}")
    return out
