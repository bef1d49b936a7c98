"""What `moca3d predict` writes for a picture: its objects as strict JSON, the overlay, the control maps."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from .. import draw
from ..errors import MocaError

CONTROL_FILE = "control.json"


def round_floats(x, digits: int = 4):
    """Numbers rounded to `digits` decimals as plain lists (JSON-ready)."""
    return np.round(np.asarray(x, dtype=np.float64), digits).tolist()


def object_json(box_px: np.ndarray, dec: dict, i: int, extra_digits: int = 0) -> dict:
    """Box i of `decode`'s arrays as strict JSON (pixels to 3 decimals, metres to 4, plus `extra_digits`);
    a box whose outputs were not finite has nulls and valid false."""
    px, m, r = 3 + extra_digits, 4 + extra_digits, 6 + extra_digits
    if not dec["valid"][i]:
        return {"box_px": round_floats(box_px, px), "valid": False,
                **dict.fromkeys(("corners_px", "depths_virtual", "depths_m", "corners_cam_m", "edges", "cuboid"))}
    return {"box_px": round_floats(box_px, px), "valid": True,
            "corners_px": round_floats(dec["corners_px"][i], px),
            "depths_virtual": round_floats(dec["depths_virtual"][i], m),
            "depths_m": round_floats(dec["depths_m"][i], m),
            "corners_cam_m": round_floats(dec["corners_cam_m"][i], m),
            "edges": draw.cuboid_edges(dec["vertex_to_corner"][i]).tolist(),
            "cuboid": {"vertex_to_corner": dec["vertex_to_corner"][i].tolist(),
                       "corners_cam_m": round_floats(dec["cuboid_cam_m"][i], m),
                       "corners_px": round_floats(dec["cuboid_px"][i], px),
                       "center_cam_m": round_floats(dec["center_cam_m"][i], m),
                       "dimensions_m": round_floats(dec["dimensions_m"][i], m),
                       "R_cam": round_floats(dec["R_cam"][i], r)}}


def objects_json(boxes: np.ndarray, ids: list, dec: dict) -> list[dict]:
    return [{"index": i, "id": ids[i] if i < len(ids) else i, **object_json(boxes[i], dec, i)}
            for i in range(len(boxes))]


def overlay(image_rgb: np.ndarray, boxes: np.ndarray, dec: dict, scale: float = 1.0) -> np.ndarray:
    """The image with each box (dashed), its cuboid (near face solid) and canonical corner indices.

    `scale`: the image's size over the pixel frame of boxes and corners (a picture decoded reduced).
    Boxes whose outputs were not finite get their 2D box only.
    """
    out = image_rgb.copy()
    t = draw.line_width(out)
    s = draw.text_scale(out)
    boxes, corners = np.asarray(boxes) * scale, dec["corners_px"] * scale
    valid = dec["valid"]
    for i in np.argsort(-np.where(valid, np.nan_to_num(dec["depths_m"].mean(axis=1)), -np.inf)):   # far first
        rgb = draw.color(int(i))
        draw.draw_box(out, boxes[i], (235, 235, 235), t)
        if valid[i]:
            draw.draw_cuboid(out, corners[i], dec["vertex_to_corner"][i], dec["depths_m"][i], rgb, t)
    for i in range(len(boxes)):
        if valid[i]:
            draw.draw_corner_labels(out, corners[i], draw.color(i), scale=0.8 * s)
        draw.draw_text(out, f"#{i}",
                       (boxes[i][0] + 2, boxes[i][1] - 4 if boxes[i][1] > 20 * s else boxes[i][3] + 18 * s),
                       draw.color(i), s)
    return out


def write_png(path: Path, image: np.ndarray) -> None:
    arr = image[..., ::-1] if image.ndim == 3 else image       # RGB -> BGR for cv2
    if not cv2.imwrite(str(path), np.ascontiguousarray(arr)):
        raise MocaError(f"{path}: cannot write PNG")


def write_control(directory: Path, shape: tuple[int, int], boxes: np.ndarray, ids: list, dec: dict,
                  K: np.ndarray, assumed: bool, thickness: int) -> dict:
    """control/: per object `edges_<i>.png` + `depth_<i>.png`, all objects `edges.png` + `depth.png`, control.json."""
    directory.mkdir()
    objects = []
    scene = []
    for i in range(len(boxes)):
        edges = draw.cuboid_edges(dec["vertex_to_corner"][i])
        item = (dec["corners_px"][i], dec["depths_m"][i], edges)
        scene.append(item)
        write_png(directory / f"edges_{i}.png", draw.edge_map(shape, item[0], edges, thickness))
        write_png(directory / f"depth_{i}.png", draw.depth_to_png16(draw.depth_edge_map(shape, [item], thickness)))
        objects.append({"index": i, "id": ids[i] if i < len(ids) else i, "box_px": round_floats(boxes[i], 3),
                        "corners_px": round_floats(dec["corners_px"][i], 3),
                        "depths_m": round_floats(dec["depths_m"][i]),
                        "edges": edges.tolist(), "near_face": draw.FACES[draw.nearest_face(
                            dec["vertex_to_corner"][i], dec["depths_m"][i])].tolist(),
                        "edges_png": f"edges_{i}.png", "depth_png": f"depth_{i}.png"})
    edges_all = np.zeros(shape, dtype=np.uint8)
    for corners, _, edges in scene:
        edges_all = np.maximum(edges_all, draw.edge_map(shape, corners, edges, thickness))
    write_png(directory / "edges.png", edges_all)
    write_png(directory / "depth.png", draw.depth_to_png16(draw.depth_edge_map(shape, scene, thickness)))
    meta = {
        "format": "moca3d-control-1",
        "width": shape[1], "height": shape[0], "K": round_floats(K, 6), "K_assumed": assumed,
        "edges_png": "uint8, 255 on the projected cuboid edges (line width thickness_px), 0 elsewhere",
        "depth_png": "uint16, metric depth along the same edges in the KITTI convention depth_m = value / 256 "
                     "(0 = no edge); interpolated in 1/z between the corners, nearest edge wins where they cross",
        "thickness_px": thickness, "corner_order": "MoCA3D canonical 2D order (bottom 4 by u, then top 4 by u)",
        "edges": "12 pairs of corner indices", "near_face": "the 4 corner indices of the face nearest the camera",
        "scene": {"edges_png": "edges.png", "depth_png": "depth.png"}, "objects": objects,
    }
    (directory / CONTROL_FILE).write_text(json.dumps(meta, indent=1, allow_nan=False) + "\n")
    return meta
