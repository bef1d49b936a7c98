"""`moca3d predict`: images + 2D boxes (+ K) -> corners, depths and a 3D box per box, with pictures.

A thin layer over `moca3d_cli.Predictor` (predictor.py holds the network side: letterbox, the
decoding of corners and depths, the cuboid). One image with boxes typed or in a box file writes
`predictions.json` + `overlay.png` (+ heatmaps.png, control/), built in a temporary sibling and
renamed into place with its manifest. Many images, folders or videos with a detector's COCO
results go through `stages/predict_many.py` (one `predictions.jsonl`, resumable).
Pictures are read as displayed (EXIF orientation applied, data/images.py `read_photo`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from .. import draw
from ..artifacts import MANIFEST, input_ref, out_lock, publish, sha256_file
from ..bounded import MAX_SMALL_BYTES, read_json, short
from ..console import log
from ..data.images import read_photo
from ..errors import MocaError
from ..geometry import letterbox_image
from ..model.backbone import checkpoint_file
from ..predictor import Predictor, check_boxes

PREDICTIONS_FILE = "predictions.json"
OVERLAY_FILE = "overlay.png"
HEATMAPS_FILE = "heatmaps.png"
CONTROL_DIR = "control"
CONTROL_FILE = "control.json"
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")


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
    min_score: float   # detections: keep score >= min_score
    categories: list   # detections: keep these category_id (empty: all)
    ignore_exif: bool   # read pictures in stored orientation (boxes refer to the stored pixels)
    max_side_px: int   # longer pictures are decoded reduced (1/2, 1/4, 1/8): a batch of them fits
    min_box_area_px: Optional[float]   # warn below this 512-frame area; None: the recipe's prepare.min_area_px
    nhead: Optional[int]   # head count of a checkpoint that records no config (model.nhead=N); None: its own


def parse_numbers(text: str, count: int, what: str) -> list[float]:
    """`"a,b,c,d"` -> floats; a MocaError naming the option otherwise."""
    parts = [p.strip() for p in str(text).split(",")]
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise MocaError(f"{what} '{text}': expected {count} comma-separated numbers") from None
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise MocaError(f"{what} '{text}': expected {count} finite comma-separated numbers, got {len(values)}")
    return values


def parse_K(text: str | None) -> np.ndarray | None:
    """`FX,FY,CX,CY` (pixels of the given image, all positive) -> 3×3 K."""
    if text is None:
        return None
    fx, fy, cx, cy = parse_numbers(text, 4, "--K")
    if min(fx, fy, cx, cy) <= 0:
        raise MocaError(f"--K '{text}': FX,FY,CX,CY must all be positive (pixels)")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def read_boxes_file(path: Path) -> tuple[list[list[float]], list]:
    """A JSON list of boxes: `[[x1,y1,x2,y2], ...]` or `[{"box": [x1,y1,x2,y2], "id": ...}, ...]`."""
    path = Path(path)
    data = read_json(path, "--boxes file", MAX_SMALL_BYTES)
    if isinstance(data, dict) and "boxes" in data:
        data = data["boxes"]
    if not isinstance(data, list) or not data:
        raise MocaError(f"{path}: expected a non-empty JSON list of boxes [x1,y1,x2,y2] "
                        f"or {{\"box\": [...], \"id\": ...}}")
    boxes, ids = [], []
    for i, item in enumerate(data):
        box, label = (item.get("box"), item.get("id", i)) if isinstance(item, dict) else (item, i)
        if not isinstance(box, list) or len(box) != 4 or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                                 for v in box):
            raise MocaError(f"{path}: box {i} field 'box': expected 4 numbers x1,y1,x2,y2, got {short(box, 80)}")
        boxes.append([float(v) for v in box])
        ids.append(label)
    return boxes, ids


def _round(x, digits: int = 4):
    return np.round(np.asarray(x, dtype=np.float64), digits).tolist()


def object_json(box_px: np.ndarray, dec: dict, i: int, extra_digits: int = 0) -> dict:
    """Box i of `decode`'s arrays as strict JSON (pixels to 3 decimals, metres to 4, plus `extra_digits`);
    a box whose outputs were not finite has nulls and valid false."""
    px, m, r = 3 + extra_digits, 4 + extra_digits, 6 + extra_digits
    if not dec["valid"][i]:
        return {"box_px": _round(box_px, px), "valid": False,
                **dict.fromkeys(("corners_px", "depths_virtual", "depths_m", "corners_cam_m", "edges", "cuboid"))}
    return {"box_px": _round(box_px, px), "valid": True,
            "corners_px": _round(dec["corners_px"][i], px),
            "depths_virtual": _round(dec["depths_virtual"][i], m),
            "depths_m": _round(dec["depths_m"][i], m),
            "corners_cam_m": _round(dec["corners_cam_m"][i], m),
            "edges": draw.cuboid_edges(dec["vertex_to_corner"][i]).tolist(),
            "cuboid": {"vertex_to_corner": dec["vertex_to_corner"][i].tolist(),
                       "corners_cam_m": _round(dec["cuboid_cam_m"][i], m),
                       "corners_px": _round(dec["cuboid_px"][i], px),
                       "center_cam_m": _round(dec["center_cam_m"][i], m),
                       "dimensions_m": _round(dec["dimensions_m"][i], m),
                       "R_cam": _round(dec["R_cam"][i], r)}}


def _objects_json(boxes: np.ndarray, ids: list, dec: dict) -> list[dict]:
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


def _write_png(path: Path, image: np.ndarray) -> None:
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
        _write_png(directory / f"edges_{i}.png", draw.edge_map(shape, item[0], edges, thickness))
        _write_png(directory / f"depth_{i}.png", draw.depth_to_png16(draw.depth_edge_map(shape, [item], thickness)))
        objects.append({"index": i, "id": ids[i] if i < len(ids) else i, "box_px": _round(boxes[i], 3),
                        "corners_px": _round(dec["corners_px"][i], 3), "depths_m": _round(dec["depths_m"][i]),
                        "edges": edges.tolist(), "near_face": draw.FACES[draw.nearest_face(
                            dec["vertex_to_corner"][i], dec["depths_m"][i])].tolist(),
                        "edges_png": f"edges_{i}.png", "depth_png": f"depth_{i}.png"})
    edges_all = np.zeros(shape, dtype=np.uint8)
    for corners, _, edges in scene:
        edges_all = np.maximum(edges_all, draw.edge_map(shape, corners, edges, thickness))
    _write_png(directory / "edges.png", edges_all)
    _write_png(directory / "depth.png", draw.depth_to_png16(draw.depth_edge_map(shape, scene, thickness)))
    meta = {
        "format": "moca3d-control-1",
        "width": shape[1], "height": shape[0], "K": _round(K, 6), "K_assumed": assumed,
        "edges_png": "uint8, 255 on the projected cuboid edges (line width thickness_px), 0 elsewhere",
        "depth_png": "uint16, metric depth along the same edges in the KITTI convention depth_m = value / 256 "
                     "(0 = no edge); interpolated in 1/z between the corners, nearest edge wins where they cross",
        "thickness_px": thickness, "corner_order": "MoCA3D canonical 2D order (bottom 4 by u, then top 4 by u)",
        "edges": "12 pairs of corner indices", "near_face": "the 4 corner indices of the face nearest the camera",
        "scene": {"edges_png": "edges.png", "depth_png": "depth.png"}, "objects": objects,
    }
    (directory / CONTROL_FILE).write_text(json.dumps(meta, indent=1, allow_nan=False) + "\n")
    return meta


def _train_run(checkpoint: Path) -> Path | None:
    """The train run a checkpoint belongs to (runs/train/NAME/checkpoints/X), if it is complete."""
    run = checkpoint.resolve().parent.parent
    if checkpoint.resolve().parent.name == "checkpoints" and (run / MANIFEST).is_file():
        try:
            if json.loads((run / MANIFEST).read_text()).get("kind") == "train":
                return run
        except (OSError, json.JSONDecodeError):
            return None
    return None




def is_video(path: Path) -> bool:
    return Path(path).suffix.lower() in VIDEO_SUFFIXES


def load_predictor(cfg: PredictConfig, checkpoint, backbone) -> Predictor:
    """The network for this run (checkpoint and backbone: paths or Hub ids), with the config's checks."""
    predictor = Predictor.from_files(checkpoint, backbone, device=cfg.device or "auto", dtype=cfg.dtype,
                                     batch_size=cfg.batch_size, min_box_area_px=cfg.min_box_area_px,
                                     model_overrides={} if cfg.nhead is None else {"nhead": cfg.nhead})
    if cfg.heatmaps and predictor.model.config.head != "heatmap":
        raise MocaError(f"--heatmaps: {predictor.checkpoint} is a '{predictor.model.config.head}' model, "
                        f"which predicts no heatmaps")
    return predictor


def run_predict(cfg: PredictConfig, inputs: list[Path], out: Path, *, checkpoint, backbone,
                boxes: list[list[float]] | None = None, ids: list | None = None, boxes_dir: Path | None = None,
                detections: Path | None = None, K: np.ndarray | None = None, resume: bool = False,
                overwrite: bool = False) -> dict:
    """Predict into `out`. One image with `boxes`: predictions.json (returned); else predictions.jsonl (stats)."""
    inputs = [Path(p) for p in inputs]
    if not inputs:
        raise MocaError("predict: name an image, a folder of images or a video")
    single = (len(inputs) == 1 and not inputs[0].is_dir() and not is_video(inputs[0]) and detections is None
              and boxes_dir is None and not resume)
    if not single:
        from .predict_many import run_predict_many

        if cfg.heatmaps or cfg.control:
            raise MocaError("--heatmaps/--control: for one image with --box/--boxes only, not with --detections, "
                            "folders, videos or several images")
        with out_lock(out):  # the JSONL grows in place, so two runs on one --out must not interleave
            return run_predict_many(cfg, inputs, out, checkpoint=checkpoint, backbone=backbone, boxes=boxes,
                                    boxes_dir=boxes_dir, detections=detections, K=K, resume=resume,
                                    overwrite=overwrite)
    return run_predict_image(cfg, inputs[0], boxes or [], out, checkpoint=checkpoint, backbone=backbone, ids=ids,
                             K=K, overwrite=overwrite)


def run_predict_image(cfg: PredictConfig, image: Path, boxes: list[list[float]], out: Path, *, checkpoint, backbone,
                      ids: list | None = None, K: np.ndarray | None = None, overwrite: bool = False) -> dict:
    """Predict the cuboid of every box of `image` into `out`; returns the predictions.json content."""
    image, out = Path(image), Path(out)
    photo = read_photo(image, apply_exif=not cfg.ignore_exif, max_side_px=cfg.max_side_px)
    check_boxes(boxes, photo.width, photo.height, image)
    if out.exists() and not overwrite and any(out.iterdir()):
        raise MocaError(f"{out}: already exists; choose another --out or pass --overwrite")
    predictor = load_predictor(cfg, checkpoint, backbone)
    item = predictor.prepare(photo, boxes, K, name=str(image))
    [(dec, heatmaps)] = predictor.run([item], heatmaps=cfg.heatmaps)
    if not dec["valid"].all():
        raise MocaError(f"{predictor.checkpoint}: the model returned non-finite corners or depths for box(es) "
                        f"{np.flatnonzero(~dec['valid']).tolist()} (a broken checkpoint?)")
    W, H, lb, K_used, assumed, boxes_px = photo.width, photo.height, item.lb, item.K, item.K_assumed, item.boxes_px
    mc, net = predictor.model.config, predictor.backbone
    ids = list(ids or []) or list(range(len(boxes_px)))
    result = {
        "image": str(image.resolve()), "width": W, "height": H,
        "camera": {"K": _round(K_used, 6), "assumed": assumed,
                   "note": ("given with --K" if not assumed else
                            "no --K: MoCA3D's virtual camera (f = 512 px at 512 px image height, so f = H = "
                            f"{K_used[1, 1]:g} px here; principal point at the image centre); metric depths and "
                            "3D corners hold for that camera only")},
        "letterbox": {"size": lb.size, "scale": lb.scale, "pad_left": lb.pad_left, "pad_top": lb.pad_top,
                      "new_w": lb.new_w, "new_h": lb.new_h},
        "model": {"checkpoint": str(predictor.checkpoint.resolve()), "head": mc.head, "backbone": net.name,
                  "backbone_sha256": net.checkpoint_sha256, "device": str(predictor.device)},
        "corner_order": "MoCA3D canonical 2D order: the 4 lowest corners in the image by u, then the 4 upper by u",
        "objects": _objects_json(boxes_px, ids, dec),
    }
    params = {"boxes_px": _round(boxes_px, 3), "K": None if assumed else _round(K_used, 6),
              "heatmaps": cfg.heatmaps, "control": cfg.control, "dtype": cfg.dtype,
              "exif": not cfg.ignore_exif}
    inputs = [{"role": "image", "path": str(image.resolve()), "id": "sha256:" + sha256_file(image)},
              input_ref("checkpoint", predictor.checkpoint), input_ref("backbone", checkpoint_file(net.checkpoint))]
    run = _train_run(predictor.checkpoint)
    if run is not None:
        inputs.append(input_ref("train", run, "train"))
    with publish(out, "predict", params, inputs, overwrite=overwrite) as pub:
        (pub.path / PREDICTIONS_FILE).write_text(json.dumps(result, indent=1, allow_nan=False) + "\n")
        _write_png(pub.path / OVERLAY_FILE, overlay(photo.rgb, boxes_px, dec, photo.scale))
        if cfg.heatmaps:
            boxes512 = item.box_norm * mc.input_size
            corners512 = lb.to_letterbox_px(dec["corners_px"])
            image512 = letterbox_image(photo.rgb, photo.letterbox_of_pixels(lb))
            montage = draw.heatmap_montage(image512, heatmaps, boxes512, corners512)
            _write_png(pub.path / HEATMAPS_FILE, montage)
        if cfg.control:
            write_control(pub.path / CONTROL_DIR, (H, W), boxes_px, ids, dec, K_used, assumed,
                          cfg.control_thickness_px)
        pub.stats = {"boxes": len(boxes_px), "K_assumed": assumed}
    log(f"predict: {len(boxes_px)} box(es) -> {out / PREDICTIONS_FILE}, {out / OVERLAY_FILE}"
        + (f", {out / HEATMAPS_FILE}" if cfg.heatmaps else "") + (f", {out / CONTROL_DIR}/" if cfg.control else ""))
    return result
