"""Pictures on numpy images (H, W, 3) uint8 RGB: cuboids, corner labels, boxes, heatmaps, control maps.

Pure functions over arrays (cv2 drawing, no file I/O), shared by `predict`, `viz` and the demo.

A cuboid's topology comes from the Omni3D / pytorch3d vertex order (v0..v3 one face, v4..v7 the
opposite one, v(i+4) behind v(i)). Corners are given in the caller's order (MoCA3D's canonical 2D
order) together with `vertex_to_corner` (8,): the index of the corner that sits at vertex v. The
face nearest the camera (smallest mean corner depth) is drawn solid, bright and lightly filled,
the opposite face dashed and dim, the four edges joining them solid at mid brightness.
"""

from __future__ import annotations

import cv2
import numpy as np

from .geometry.iou3d import FACES

# The 12 edges of the Omni3D vertex order: both face loops, then the joins v(i) - v(i+4).
EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                  [0, 4], [1, 5], [2, 6], [3, 7]])
OPPOSITE_FACE = np.array([5, 2, 1, 4, 3, 0])   # FACES[i] and FACES[OPPOSITE_FACE[i]] share no vertex

PALETTE = ((255, 70, 70), (60, 200, 255), (255, 210, 0), (80, 230, 100), (255, 120, 230), (255, 150, 40),
           (150, 130, 255), (0, 230, 200), (210, 255, 90), (255, 255, 255))


def color(k: int) -> tuple[int, int, int]:
    return PALETTE[k % len(PALETTE)]


def line_width(image: np.ndarray) -> int:
    """Base line width for an image: 1 px up to ~700 px, growing with the longer side."""
    return max(1, int(round(max(image.shape[:2]) / 700)))


def _shade(rgb, factor: float) -> tuple[int, int, int]:
    return tuple(int(round(c * factor)) for c in rgb)


def _pt(p) -> tuple[int, int]:
    """Pixel coordinates -> cv2 fixed point (4 fractional bits), sub-pixel exact as the renderer of `synth`."""
    return int(round(float(p[0]) * 16)), int(round(float(p[1]) * 16))


def _line(image, p, q, rgb, thickness: int) -> None:
    cv2.line(image, _pt(p), _pt(q), rgb, thickness, cv2.LINE_AA, shift=4)


def dashed_line(image: np.ndarray, p, q, rgb, thickness: int, dash_px: float | None = None) -> None:
    p, q = np.asarray(p, dtype=np.float64), np.asarray(q, dtype=np.float64)
    length = float(np.linalg.norm(q - p))
    dash = dash_px or 4.0 * thickness + 4.0
    n = max(1, int(length / dash))
    for i in range(0, n, 2):
        _line(image, p + (q - p) * i / n, p + (q - p) * min(i + 1, n) / n, rgb, thickness)


def cuboid_edges(vertex_to_corner) -> np.ndarray:
    """(12, 2) edges as pairs of corner indices, for corners whose vertex v is corner vertex_to_corner[v]."""
    return np.asarray(vertex_to_corner)[EDGES]


def nearest_face(vertex_to_corner, depths) -> int:
    """Index into FACES of the face with the smallest mean corner depth."""
    v2c = np.asarray(vertex_to_corner)
    return int(np.argmin(np.asarray(depths, dtype=np.float64)[v2c[FACES]].mean(axis=1)))


def draw_cuboid(image: np.ndarray, corners_px, vertex_to_corner, depths, rgb, thickness: int | None = None,
                fill_alpha: float = 0.18) -> np.ndarray:
    """Draw a cuboid's 12 edges in place; near face solid and filled, far face dashed. Returns `image`."""
    corners = np.asarray(corners_px, dtype=np.float64)
    v2c = np.asarray(vertex_to_corner)
    t = thickness or line_width(image)
    near = nearest_face(v2c, depths)
    far = OPPOSITE_FACE[near]
    if fill_alpha > 0:
        layer = image.copy()
        poly = np.array([_pt(corners[c]) for c in v2c[FACES[near]]], dtype=np.int32)
        cv2.fillPoly(layer, [poly], rgb, cv2.LINE_AA, shift=4)
        cv2.addWeighted(layer, fill_alpha, image, 1 - fill_alpha, 0, dst=image)
    near_v, far_v = set(FACES[near].tolist()), set(FACES[far].tolist())
    styled = []
    for a, b in EDGES:
        if a in far_v and b in far_v:
            styled.append((0, a, b))            # far face: drawn first, dashed and dim
        elif a in near_v and b in near_v:
            styled.append((2, a, b))            # near face: last, on top
        else:
            styled.append((1, a, b))
    for level, a, b in sorted(styled):
        p, q = corners[v2c[a]], corners[v2c[b]]
        if level == 0:
            dashed_line(image, p, q, _shade(rgb, 0.55), t)
        elif level == 1:
            _line(image, p, q, _shade(rgb, 0.8), t)
        else:
            _line(image, p, q, rgb, t + 1)
    return image


def draw_wireframe(image: np.ndarray, corners_px, rgb, dashed: bool, thickness: int | None = None) -> np.ndarray:
    """A cuboid's 12 edges in one style, for corners (8, 2) in Omni3D vertex order (GT vs prediction)."""
    corners = np.asarray(corners_px, dtype=np.float64)
    t = thickness or line_width(image)
    for a, b in EDGES:
        (dashed_line if dashed else _line)(image, corners[a], corners[b], rgb, t)
    return image


def draw_box(image: np.ndarray, box_px, rgb, thickness: int | None = None, dashed: bool = True) -> np.ndarray:
    """An axis-aligned box x1, y1, x2, y2 (pixels, continuous) in place."""
    x1, y1, x2, y2 = (float(v) for v in box_px)
    t = thickness or line_width(image)
    corners = [(x1, y1), (x2, y1), (x2, y2), (x1, y2)]
    for i in range(4):
        p, q = corners[i], corners[(i + 1) % 4]
        (dashed_line if dashed else _line)(image, p, q, rgb, t)
    return image


def text_scale(image: np.ndarray) -> float:
    return max(0.4, max(image.shape[:2]) / 1600)


def draw_text(image: np.ndarray, text: str, org, rgb, scale: float | None = None) -> np.ndarray:
    """Text with a dark outline so it reads on any background; `org` is the baseline start (pixels)."""
    s = scale or text_scale(image)
    t = max(1, int(round(s * 1.6)))
    x, y = int(round(org[0])), int(round(org[1]))
    # Shifted copies, not a thicker stroke: Hershey glyphs advance with the thickness, so a thick
    # outline would drift away from the text.
    for dx, dy in ((-1, -1), (-1, 1), (1, -1), (1, 1), (0, 2), (2, 0), (0, -2), (-2, 0)):
        cv2.putText(image, text, (x + dx, y + dy), cv2.FONT_HERSHEY_SIMPLEX, s, (0, 0, 0), t, cv2.LINE_AA)
    cv2.putText(image, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, s, rgb, t, cv2.LINE_AA)
    return image


def draw_corner_labels(image: np.ndarray, corners_px, rgb, labels=None, scale: float | None = None) -> np.ndarray:
    """A dot on every corner and its label (default: its index) just beside it."""
    corners = np.asarray(corners_px, dtype=np.float64)
    labels = [str(i) for i in range(len(corners))] if labels is None else [str(v) for v in labels]
    s = scale or text_scale(image)
    r = max(2, int(round(3 * s + 1)))
    centre = corners.mean(axis=0)
    for p, label in zip(corners, labels, strict=True):
        cv2.circle(image, _pt(p), r * 16, (0, 0, 0), -1, cv2.LINE_AA, shift=4)
        cv2.circle(image, _pt(p), (r - 1) * 16, rgb, -1, cv2.LINE_AA, shift=4)
        (w, h), _ = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, s, 1)
        # Put the label on the outer side of the corner, away from the box centre.
        d = p - centre
        d = d / max(float(np.linalg.norm(d)), 1e-9)
        org = p + d * (r + 0.6 * max(w, h)) - np.array([w / 2, -h / 2])
        draw_text(image, label, org, (255, 255, 255), s)
    return image


def shade_padding(image: np.ndarray, padding_mask: np.ndarray, rgb=(0, 60, 120), alpha: float = 0.5) -> np.ndarray:
    """Tint the letterbox padding (mask True) so it is told apart from black image content."""
    tint = np.array(rgb, dtype=np.float32)
    out = image.astype(np.float32)
    out[padding_mask] = out[padding_mask] * (1 - alpha) + tint * alpha
    image[...] = np.clip(out, 0, 255).astype(np.uint8)
    return image


def heatmap_tile(image512: np.ndarray, heatmap: np.ndarray, box_px512, corner_px512, tile: int = 144) -> np.ndarray:
    """One corner's heatmap over the letterboxed image, cropped around the box and its surroundings."""
    size = image512.shape[0]
    x1, y1, x2, y2 = (float(v) for v in box_px512)
    side = float(np.clip(1.8 * max(x2 - x1, y2 - y1), 64, size))
    cx, cy = (x1 + x2) / 2, (y1 + y2) / 2
    left = int(round(np.clip(cx - side / 2, 0, size - side)))
    top = int(round(np.clip(cy - side / 2, 0, size - side)))
    s = int(round(side))
    hm = cv2.resize(heatmap.astype(np.float32), (size, size), interpolation=cv2.INTER_LINEAR)
    hm = hm[top:top + s, left:left + s]
    lo = float(hm.min())
    hm = (hm - lo) / max(float(hm.max()) - lo, 1e-6)      # per tile, so a weak peak still shows
    heat = cv2.applyColorMap(np.uint8(255 * hm), cv2.COLORMAP_INFERNO)[..., ::-1]
    crop = image512[top:top + s, left:left + s]
    blend = cv2.addWeighted(crop, 0.45, heat, 0.55, 0)
    blend = cv2.resize(blend, (tile, tile), interpolation=cv2.INTER_AREA if s > tile else cv2.INTER_LINEAR)
    f = tile / s
    u, v = (float(corner_px512[0]) - left) * f, (float(corner_px512[1]) - top) * f
    cv2.drawMarker(blend, (int(round(u)), int(round(v))), (255, 255, 255), cv2.MARKER_CROSS, 10, 1, cv2.LINE_AA)
    return blend


def heatmap_montage(image512: np.ndarray, heatmaps: np.ndarray, boxes_px512: np.ndarray, corners_px512: np.ndarray,
                    tile: int = 144) -> np.ndarray:
    """(B, K, h, w) heatmaps -> one picture: a row per object, a column per corner, labelled."""
    b, k = heatmaps.shape[:2]
    pad, head = 4, 22
    out = np.full((head + b * (tile + pad), 40 + k * (tile + pad), 3), 24, dtype=np.uint8)
    for j in range(k):
        draw_text(out, f"corner {j}", (40 + j * (tile + pad) + 6, 16), (230, 230, 230), 0.45)
    for i in range(b):
        y = head + i * (tile + pad)
        draw_text(out, f"#{i}", (6, y + tile // 2 + 6), color(i), 0.5)
        for j in range(k):
            x = 40 + j * (tile + pad)
            out[y:y + tile, x:x + tile] = heatmap_tile(image512, heatmaps[i, j], boxes_px512[i], corners_px512[i, j],
                                                       tile)
    return out


def edge_map(shape: tuple[int, int], corners_px, edges, thickness: int = 2) -> np.ndarray:
    """(H, W) uint8: 255 on the projected edges (pairs of corner indices), 0 elsewhere."""
    out = np.zeros(shape, dtype=np.uint8)
    corners = np.asarray(corners_px, dtype=np.float64)
    for a, b in np.asarray(edges):
        cv2.line(out, _pt(corners[a]), _pt(corners[b]), 255, thickness, cv2.LINE_8, shift=4)
    return out


def depth_edge_map(shape: tuple[int, int], objects, thickness: int = 2, step_px: float = 2.0) -> np.ndarray:
    """(H, W) float32 metric depth along the projected edges of several objects, 0 elsewhere.

    `objects` is a list of (corners_px (8, 2), depths_m (8,), edges (12, 2)). Along an edge the
    depth is interpolated linearly in 1/z (exact for a straight 3D edge under perspective); where
    edges overlap the nearest one wins (short segments drawn far to near).
    """
    segments = []
    for corners_px, depths_m, edges in objects:
        corners = np.asarray(corners_px, dtype=np.float64)
        inv = 1.0 / np.maximum(np.asarray(depths_m, dtype=np.float64), 1e-6)
        for a, b in np.asarray(edges):
            n = max(1, int(np.ceil(np.linalg.norm(corners[b] - corners[a]) / step_px)))
            t = np.linspace(0.0, 1.0, n + 1)
            pts = corners[a] + (corners[b] - corners[a]) * t[:, None]
            tm = (t[:-1] + t[1:]) / 2
            z = 1.0 / (inv[a] + (inv[b] - inv[a]) * tm)
            segments.extend(zip(z, pts[:-1], pts[1:], strict=True))
    out = np.zeros(shape, dtype=np.float32)
    for z, p, q in sorted(segments, key=lambda s: -s[0]):
        cv2.line(out, _pt(p), _pt(q), float(z), thickness, cv2.LINE_8, shift=4)
    return out


def depth_to_png16(depth_m: np.ndarray) -> np.ndarray:
    """KITTI depth-PNG convention: uint16 = round(depth · 256), 0 = no value (up to 255.99 m)."""
    return np.clip(np.round(np.asarray(depth_m, dtype=np.float64) * 256.0), 0, 65535).astype(np.uint16)


def hstack(images: list[np.ndarray], gap: int = 8, background: int = 24) -> np.ndarray:
    """Side by side, top-aligned, on a dark background."""
    h = max(im.shape[0] for im in images)
    w = sum(im.shape[1] for im in images) + gap * (len(images) - 1)
    out = np.full((h, w, 3), background, dtype=np.uint8)
    x = 0
    for im in images:
        out[:im.shape[0], x:x + im.shape[1]] = im
        x += im.shape[1] + gap
    return out


def draw_results(image_rgb: np.ndarray, results, labels=None, scale: float = 1.0,
                 free_corners: bool = False) -> np.ndarray:
    """A copy of the image with each result's box (dashed), rectified cuboid (near face solid, far face
    dashed) and label (`labels[i]`, default `#i`); `free_corners`: also the network's 8 corners with
    their canonical indices. `results`: `results.BoxResult`s; `scale`: the image's size over their
    pixel frame (a picture decoded reduced). A box whose outputs were not finite gets its 2D box only.
    """
    out = image_rgb.copy()
    t, s = line_width(out), text_scale(out)
    labels = [f"#{i}" for i in range(len(results))] if labels is None else list(labels)
    if len(labels) != len(results):
        raise ValueError(f"{len(labels)} labels for {len(results)} results")
    depth = [float(np.mean(r.cuboid.corners_cam_m[:, 2])) if r.valid else -np.inf for r in results]
    for i in np.argsort(-np.asarray(depth, dtype=np.float64), kind="stable"):     # far first, near on top
        r, rgb = results[i], color(int(i))
        draw_box(out, np.asarray(r.box_px) * scale, (235, 235, 235), t)
        if r.valid:
            draw_cuboid(out, np.asarray(r.cuboid.corners_px) * scale, np.arange(8), r.cuboid.corners_cam_m[:, 2],
                        rgb, t)
    taken: list = []
    for i, r in enumerate(results):
        box = np.asarray(r.box_px) * scale
        if r.valid and free_corners:
            draw_corner_labels(out, np.asarray(r.corners_px) * scale, color(i), scale=0.8 * s)
        draw_text(out, labels[i], label_origin(out, labels[i], box, s, taken), color(i), s)
    return out


def label_origin(image: np.ndarray, text: str, box, scale: float, taken: list) -> tuple[float, float]:
    """Where a box's label goes: above its top-left corner, else below its bottom, else stepped down inside
    the box, the first place clear of the labels already placed (`taken`, their rectangles, extended by
    this one's), so that a crowded scene's labels do not print over each other."""
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, max(1, int(round(scale * 1.6))))
    h += base + 2
    x = float(np.clip(box[0] + 2, 0, max(0, image.shape[1] - w)))
    candidates = [box[1] - 4, box[3] + h] + [box[1] + h * (k + 1) for k in range(max(1, int((box[3] - box[1]) // h)))]
    candidates = [y for y in candidates if h <= y <= image.shape[0]] or [float(min(max(box[1] - 4, h),
                                                                                   image.shape[0]))]

    def clear(y: float) -> bool:
        return all(x + w < a or a + aw < x or y < b - bh or b < y - h for a, b, aw, bh in taken)

    y = next((y for y in candidates if clear(y)), candidates[0])
    taken.append((x, y, w, h))
    return x, y
