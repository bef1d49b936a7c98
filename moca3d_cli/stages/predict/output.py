"""What `moca3d predict` writes for a picture: its objects as strict JSON, the overlay, the control maps."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ... import draw
from ...artifacts.writers import write_json
from ...errors import MocaError

CONTROL_FILE = "control.json"


def round_floats(x, digits: int = 4):
    """Numbers rounded to `digits` decimals as plain lists (JSON-ready)."""
    return np.round(np.asarray(x, dtype=np.float64), digits).tolist()


def detection_fields(det, file_name: str) -> dict:
    """What a box came with, as every predict output names it: its index among the detections (or the
    --box/--boxes boxes), the detector's score, category_id and image_id, and the file name it gave
    (else the picture's own name)."""
    return {"detection": det.index, "score": det.score, "category_id": det.category_id, "image_id": det.image_id,
            "file_name": det.file_name if det.file_name is not None else file_name}


def box_counts(results) -> dict:
    """How many of an image's boxes the input contract clipped to the picture, and dropped as wholly outside it."""
    return {"clipped": sum(r.clipped for r in results), "dropped_outside": results.dropped_outside}


def overlay_labels(dets) -> list[str]:
    """`#detection score category` per box: the overlay's numbers are the output's."""
    return [" ".join([f"#{d.index}"] + ([f"{d.score:.2f}"] if d.score is not None else [])
                     + ([str(d.category_id)] if d.category_id is not None else [])) for d in dets]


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
    write_json(directory / CONTROL_FILE, meta, allow_nan=False)
    return meta
