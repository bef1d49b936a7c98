"""`moca3d predict`: one image + 2D boxes (+ K) -> corners, depths and a 3D box per box, with pictures.

One backbone pass per image serves all its boxes. The image is letterboxed exactly as
`cache-features` does (data/images.py), so a model trained on cached features sees the same
pixels; the network's 512-frame corners are un-letterboxed back to original-image pixels.
Virtual depth (Z·H/f_y) becomes metric depth with K — the given one, or, without K, the
virtual camera the depth is defined for (f = 512 px at a 512 px image height, i.e. f = H for this
image, principal point at the image centre), which is flagged as assumed. Unprojected corners are
rectified to a cuboid with the evaluation's geometry (PCA vertex order + Kabsch).

The output directory is built in a temporary sibling and renamed into place with its manifest.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
import torch

from .. import draw
from ..artifacts import MANIFEST, input_ref, publish, sha256_file
from ..console import log
from ..data.images import load_image_rgb, to_model_input
from ..devices import resolve_device
from ..errors import MocaError
from ..geometry import Letterbox, letterbox, letterbox_image, unproject, virtual_to_depth
from ..geometry.camera import VIRTUAL_FOCAL_PX, VIRTUAL_HEIGHT_PX
from ..geometry.cuboid import infer_vertex_order, kabsch_cuboid
from ..model import load_model
from ..model.backbone import checkpoint_file, load_backbone

PREDICTIONS_FILE = "predictions.json"
OVERLAY_FILE = "overlay.png"
HEATMAPS_FILE = "heatmaps.png"
CONTROL_DIR = "control"
CONTROL_FILE = "control.json"
MIN_BOX_AREA_PX512 = 1024.0   # the training filter's smallest box, in the 512 frame


@dataclass
class PredictConfig:
    device: Optional[str] = None      # None: CUDA when available
    dtype: str = "auto"               # backbone compute dtype, as `cache-features` (auto, fp32, bf16, fp16)
    heatmaps: bool = False            # write heatmaps.png
    control: bool = False             # write control/ (edge and depth maps for generation pipelines)
    control_thickness_px: int = 2
    ids: list = field(default_factory=list)   # optional label per box (from --boxes)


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
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise MocaError(f"{path}: cannot read --boxes file ({exc.strerror or exc})") from None
    except json.JSONDecodeError as exc:
        raise MocaError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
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
            raise MocaError(f"{path}: box {i} field 'box': expected 4 numbers x1,y1,x2,y2, got {json.dumps(box)[:80]}")
        boxes.append([float(v) for v in box])
        ids.append(label)
    return boxes, ids


def check_boxes(boxes: list[list[float]], width: int, height: int, image: Path) -> np.ndarray:
    """(B, 4) boxes inside the image with positive width and height, else a MocaError naming the box."""
    if not boxes:
        raise MocaError("no box given: pass --box X1,Y1,X2,Y2 (repeatable) or --boxes FILE.json")
    out = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    for i, (x1, y1, x2, y2) in enumerate(out):
        text = ",".join(f"{v:g}" for v in (x1, y1, x2, y2))
        if not np.isfinite(out[i]).all():
            raise MocaError(f"box {i} ({text}): coordinates must be finite")
        if x2 <= x1 or y2 <= y1:
            raise MocaError(f"box {i} ({text}): empty; need x1 < x2 and y1 < y2 (pixels, x1,y1 top-left)")
        if x1 < 0 or y1 < 0 or x2 > width or y2 > height:
            raise MocaError(f"box {i} ({text}): outside the {width}x{height} image {image}; "
                            f"clip it to 0..{width}, 0..{height}")
    return out


def camera(K: np.ndarray | None, width: int, height: int) -> tuple[np.ndarray, bool]:
    """The given K, or the virtual camera scaled to this image (f = H, centred principal point)."""
    if K is not None:
        return K, False
    f = VIRTUAL_FOCAL_PX * height / VIRTUAL_HEIGHT_PX
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]]), True


def cuboid_pose(cuboid_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 8, 3) cuboids in Omni3D vertex order -> centre (N, 3), dimensions [w, h, l] (N, 3), R_cam (N, 3, 3).

    The inverse of Omni3D's box construction R·(±l/2, ±h/2, ±w/2) + centre: local x runs v0→v1
    (length l), y v0→v3 (height h), z v0→v4 (width w). R is the nearest rotation to the edge frame.
    """
    c = np.asarray(cuboid_cam, dtype=np.float64)
    axes = np.stack([c[:, 1] - c[:, 0], c[:, 3] - c[:, 0], c[:, 4] - c[:, 0]], axis=-1)   # columns x, y, z
    lengths = np.linalg.norm(axes, axis=1)
    u, _, vh = np.linalg.svd(axes / np.maximum(lengths[:, None, :], 1e-12))
    rot = u @ vh
    flip = np.linalg.det(rot) < 0          # a mirrored frame: keep x and y, turn z around
    rot[flip, :, 2] *= -1
    return c.mean(axis=1), lengths[:, [2, 1, 0]], rot


def decode(corners_px512: np.ndarray, depths_virtual: np.ndarray, lb: Letterbox, K: np.ndarray) -> dict:
    """Network outputs for B boxes of one image -> image-space and camera-space predictions.

    corners_px512 (B, 8, 2) letterbox pixels, depths_virtual (B, 8) -> `corners_px` (B, 8, 2) original
    pixels, `depths_m` (B, 8), `corners_cam_m` (B, 8, 3), `vertex_to_corner` (B, 8) (the corner at
    each Omni3D vertex), `cuboid_cam_m` (B, 8, 3) rectified, Omni3D order, `cuboid_px` its projection,
    `center_cam_m`, `dimensions_m` ([w, h, l]), `R_cam`.
    """
    corners_px = lb.from_letterbox_px(np.asarray(corners_px512, dtype=np.float64))
    depths_m = virtual_to_depth(depths_virtual, lb.height, K[1, 1])
    points = unproject(corners_px, depths_m, K)
    # The principal axes themselves (not the reference's mirrored yaw, which can spoil the fit).
    order = infer_vertex_order(points, reference_yaw=False)
    cuboid = kabsch_cuboid(np.take_along_axis(points, order[..., None], axis=1))
    centre, dims, rot = cuboid_pose(cuboid)
    proj = cuboid @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        cuboid_px = proj[..., :2] / proj[..., 2:3]
    return {"corners_px": corners_px, "depths_virtual": np.asarray(depths_virtual, dtype=np.float64),
            "depths_m": depths_m, "corners_cam_m": points, "vertex_to_corner": order, "cuboid_cam_m": cuboid,
            "cuboid_px": cuboid_px, "center_cam_m": centre, "dimensions_m": dims, "R_cam": rot}


def _round(x, digits: int = 4):
    return np.round(np.asarray(x, dtype=np.float64), digits).tolist()


def _objects_json(boxes: np.ndarray, ids: list, dec: dict) -> list[dict]:
    objects = []
    for i in range(len(boxes)):
        objects.append({
            "index": i, "id": ids[i] if i < len(ids) else i, "box_px": _round(boxes[i], 3),
            "corners_px": _round(dec["corners_px"][i], 3),
            "depths_virtual": _round(dec["depths_virtual"][i]),
            "depths_m": _round(dec["depths_m"][i]),
            "corners_cam_m": _round(dec["corners_cam_m"][i]),
            "edges": draw.cuboid_edges(dec["vertex_to_corner"][i]).tolist(),
            "cuboid": {"vertex_to_corner": dec["vertex_to_corner"][i].tolist(),
                       "corners_cam_m": _round(dec["cuboid_cam_m"][i]),
                       "corners_px": _round(dec["cuboid_px"][i], 3),
                       "center_cam_m": _round(dec["center_cam_m"][i]),
                       "dimensions_m": _round(dec["dimensions_m"][i]),
                       "R_cam": _round(dec["R_cam"][i], 6)},
        })
    return objects


def overlay(image_rgb: np.ndarray, boxes: np.ndarray, dec: dict) -> np.ndarray:
    """The image with each box (dashed), its cuboid (near face solid) and canonical corner indices."""
    out = image_rgb.copy()
    t = draw.line_width(out)
    s = draw.text_scale(out)
    for i in np.argsort(-dec["depths_m"].mean(axis=1)):      # far objects first
        rgb = draw.color(int(i))
        draw.draw_box(out, boxes[i], (235, 235, 235), t)
        draw.draw_cuboid(out, dec["corners_px"][i], dec["vertex_to_corner"][i], dec["depths_m"][i], rgb, t)
    for i in range(len(boxes)):
        draw.draw_corner_labels(out, dec["corners_px"][i], draw.color(i), scale=0.8 * s)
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
    (directory / CONTROL_FILE).write_text(json.dumps(meta, indent=1) + "\n")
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


def run_predict(image: Path, boxes: list[list[float]], checkpoint: Path, backbone: Path, out: Path,
                K: np.ndarray | None = None, cfg: PredictConfig | None = None, overwrite: bool = False) -> dict:
    """Predict the cuboid of every box of `image` into `out`; returns the predictions.json content."""
    cfg = cfg or PredictConfig()
    image, checkpoint, backbone, out = Path(image), Path(checkpoint), Path(backbone), Path(out)
    rgb = load_image_rgb(image)
    H, W = rgb.shape[:2]
    boxes_px = check_boxes(boxes, W, H, image)
    if K is not None and (K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0):
        raise MocaError("K: expected a 3x3 intrinsics matrix with positive focal lengths")
    if out.exists() and not overwrite and any(out.iterdir()):
        raise MocaError(f"{out}: already exists; choose another --out or pass --overwrite")
    if not checkpoint.is_file():
        raise MocaError(f"{checkpoint}: checkpoint not found (a MoCA3D .safetensors or torch.save'd state dict)")
    device = resolve_device(cfg.device)
    model = load_model(checkpoint).to(device)
    net = load_backbone(backbone, device, cfg.dtype)
    mc = model.config
    if net.embed_dim != mc.feature_channels:
        raise MocaError(f"{checkpoint}: the model takes {mc.feature_channels}-channel features, the backbone "
                        f"{backbone} gives {net.embed_dim}; use the backbone the model was trained with")
    if net.patch_size != mc.patch_size:
        raise MocaError(f"{checkpoint}: the model expects patch size {mc.patch_size}, the backbone {backbone} "
                        f"has {net.patch_size}")
    if cfg.heatmaps and mc.head != "heatmap":
        raise MocaError(f"--heatmaps: {checkpoint} is a '{mc.head}' model, which predicts no heatmaps")
    K_used, assumed = camera(K, W, H)

    lb = letterbox(W, H, mc.input_size)
    box_norm = lb.to_norm(boxes_px.reshape(-1, 2, 2)).reshape(-1, 4)
    small = ((box_norm[:, 2] - box_norm[:, 0]) * (box_norm[:, 3] - box_norm[:, 1]) * mc.input_size ** 2
             < MIN_BOX_AREA_PX512)
    for i in np.flatnonzero(small):
        log(f"predict: box {i} covers less than {MIN_BOX_AREA_PX512:g} px² of the {mc.input_size} frame; "
            f"training saw no boxes that small, expect a rough answer")
    with torch.inference_mode():
        feats = net.features(to_model_input(rgb, lb)[None].to(device))
        n = len(boxes_px)
        outputs = model(feats.expand(n, -1, -1, -1).float(),
                        torch.as_tensor(box_norm, dtype=torch.float32, device=device),
                        torch.from_numpy(lb.padding_mask()).to(device)[None].expand(n, -1, -1))
    corners512 = outputs["corners_px"].float().cpu().numpy()
    dec = decode(corners512, outputs["depths_virtual"].float().cpu().numpy(), lb, K_used)
    if not np.isfinite(dec["corners_px"]).all() or not np.isfinite(dec["depths_m"]).all():
        raise MocaError(f"{checkpoint}: the model returned non-finite corners or depths (a broken checkpoint?)")

    ids = list(cfg.ids) or list(range(len(boxes_px)))
    result = {
        "image": str(image.resolve()), "width": W, "height": H,
        "camera": {"K": _round(K_used, 6), "assumed": assumed,
                   "note": ("given with --K" if not assumed else
                            "no --K: MoCA3D's virtual camera (f = 512 px at 512 px image height, so f = H = "
                            f"{K_used[1, 1]:g} px here; principal point at the image centre); metric depths and "
                            "3D corners hold for that camera only")},
        "letterbox": {"size": lb.size, "scale": lb.scale, "pad_left": lb.pad_left, "pad_top": lb.pad_top,
                      "new_w": lb.new_w, "new_h": lb.new_h},
        "model": {"checkpoint": str(checkpoint.resolve()), "head": mc.head, "backbone": net.name,
                  "backbone_sha256": net.checkpoint_sha256, "device": str(device)},
        "corner_order": "MoCA3D canonical 2D order: the 4 lowest corners in the image by u, then the 4 upper by u",
        "objects": _objects_json(boxes_px, ids, dec),
    }
    params = {"boxes_px": _round(boxes_px, 3), "K": None if assumed else _round(K_used, 6),
              "heatmaps": cfg.heatmaps, "control": cfg.control, "dtype": cfg.dtype}
    inputs = [{"role": "image", "path": str(image.resolve()), "id": "sha256:" + sha256_file(image)},
              input_ref("checkpoint", checkpoint), input_ref("backbone", checkpoint_file(backbone))]
    run = _train_run(checkpoint)
    if run is not None:
        inputs.append(input_ref("train", run, "train"))
    with publish(out, "predict", params, inputs, overwrite=overwrite) as pub:
        (pub.path / PREDICTIONS_FILE).write_text(json.dumps(result, indent=1) + "\n")
        _write_png(pub.path / OVERLAY_FILE, overlay(rgb, boxes_px, dec))
        if cfg.heatmaps:
            boxes512 = box_norm * mc.input_size
            montage = draw.heatmap_montage(letterbox_image(rgb, lb), outputs["heatmaps"].float().cpu().numpy(),
                                           boxes512, corners512)
            _write_png(pub.path / HEATMAPS_FILE, montage)
        if cfg.control:
            write_control(pub.path / CONTROL_DIR, (H, W), boxes_px, ids, dec, K_used, assumed,
                          cfg.control_thickness_px)
        pub.stats = {"boxes": len(boxes_px), "K_assumed": assumed}
    log(f"predict: {len(boxes_px)} box(es) -> {out / PREDICTIONS_FILE}, {out / OVERLAY_FILE}"
        + (f", {out / HEATMAPS_FILE}" if cfg.heatmaps else "") + (f", {out / CONTROL_DIR}/" if cfg.control else ""))
    return result
