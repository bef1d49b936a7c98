"""`moca3d synth`: a synthetic dataset in the real Omni3D layout, the demo's and the tests' data.

Four sources mimic Omni3D's spread of cameras (wide and 1600x900 driving cameras, two indoor
sensors, portrait object-centric phones); cuboids with random size, distance and pose are drawn
as opaque shaded faces in depth order over a textured background. Every annotation field is
filled the way Omni3D fills it (boxes from the rendered visible mask, truncation, visibility,
-1 where a source lacks a measurement), including objects that the filters must drop.

In a photo the category is visible, and with it a size prior: a car's width tells its distance.
So each category has a look of its own (`LOOKS`): a body colour (jittered a little per object), a
top colour, and a pattern family drawn in perspective on the faces (bands along the height, ribs
along the length, a grid, or plain), with its proportions from `CATEGORY_DIMS`. The pattern lines
also carry the faces' orientation, as edges and windows do in a photo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ..artifacts.manifest import publish_dir
from ..artifacts.writers import write_json
from ..console import log, progress_bar
from ..errors import MocaError

OMNI3D_DIR = "Omni3D"
SPLIT_SHARES = (("train", 0.7), ("val", 0.15), ("test", 0.15))

# name -> (w, h, l) in metres, as Omni3D's `dimensions`.
CATEGORY_DIMS = {
    "car": (1.8, 1.5, 4.3), "pedestrian": (0.6, 1.75, 0.8), "cyclist": (0.6, 1.7, 1.7),
    "van": (2.0, 2.1, 5.0), "truck": (2.5, 3.0, 8.0), "bus": (2.8, 3.2, 11.0),
    "traffic cone": (0.4, 0.7, 0.4), "barrier": (2.0, 1.0, 0.5), "motorcycle": (0.8, 1.4, 2.1),
    "chair": (0.5, 0.9, 0.5), "table": (0.9, 0.75, 1.4), "sofa": (0.9, 0.85, 2.0), "bed": (1.6, 0.6, 2.0),
    "cabinet": (0.5, 1.0, 0.9), "night stand": (0.45, 0.55, 0.5), "bookcase": (0.35, 1.8, 0.9),
    "box": (0.4, 0.3, 0.5), "lamp": (0.3, 0.5, 0.3),
    "cup": (0.09, 0.11, 0.09), "bottle": (0.08, 0.25, 0.08), "laptop": (0.25, 0.22, 0.34),
    "shoes": (0.11, 0.11, 0.28), "cereal box": (0.08, 0.3, 0.2), "camera": (0.08, 0.09, 0.13),
    "dontcare": (1.0, 1.0, 1.0),
}


@dataclass(frozen=True)
class Look:
    body_rgb: tuple      # the side faces' colour, jittered ±JITTER per object
    top_rgb: tuple       # the faces seen from above or below (roof, table top, lid)
    pattern: str         # "plain" | "bands" (lines across the height) | "ribs" (across the length) | "grid"
    lines: int           # pattern lines per face and direction


JITTER = 18.0
LOOKS = {
    "car": Look((200, 30, 30), (60, 60, 70), "bands", 1),
    "pedestrian": Look((40, 90, 200), (230, 190, 150), "plain", 0),
    "cyclist": Look((230, 200, 40), (40, 40, 40), "ribs", 2),
    "van": Look((235, 235, 235), (120, 120, 130), "bands", 2),
    "truck": Look((40, 140, 60), (200, 200, 200), "ribs", 4),
    "bus": Look((240, 150, 30), (230, 230, 230), "grid", 3),
    "traffic cone": Look((255, 110, 0), (250, 250, 250), "bands", 2),
    "barrier": Look((250, 250, 250), (200, 30, 30), "ribs", 5),
    "motorcycle": Look((20, 20, 20), (180, 180, 190), "bands", 1),
    "chair": Look((150, 90, 40), (90, 50, 20), "ribs", 2),
    "table": Look((210, 170, 110), (240, 220, 180), "plain", 0),
    "sofa": Look((110, 40, 120), (160, 90, 170), "bands", 1),
    "bed": Look((240, 240, 255), (140, 170, 230), "bands", 2),
    "cabinet": Look((130, 80, 50), (200, 160, 120), "grid", 2),
    "night stand": Look((90, 60, 40), (180, 140, 100), "bands", 2),
    "bookcase": Look((60, 40, 30), (200, 60, 60), "grid", 4),
    "box": Look((190, 140, 80), (210, 170, 110), "ribs", 1),
    "lamp": Look((250, 240, 170), (255, 255, 220), "plain", 0),
    "cup": Look((250, 250, 250), (60, 40, 30), "bands", 1),
    "bottle": Look((40, 160, 90), (220, 220, 220), "bands", 3),
    "laptop": Look((170, 175, 185), (30, 30, 40), "plain", 0),
    "shoes": Look((230, 60, 120), (250, 250, 250), "ribs", 3),
    "cereal box": Look((250, 200, 30), (220, 40, 40), "grid", 2),
    "camera": Look((30, 30, 30), (120, 120, 120), "ribs", 1),
    "dontcare": Look((128, 128, 128), (128, 128, 128), "plain", 0),
}
assert LOOKS.keys() == CATEGORY_DIMS.keys()
# FACES' indices by the object axis of their normal: top and bottom (y), and the two ends (x), whose
# vertex order starts along the height rather than along the length.
TOP_FACES = (2, 3)
END_FACES = (4, 5)
CATEGORIES = [{"id": i, "name": n, "supercategory": ""} for i, n in enumerate(CATEGORY_DIMS)]
CATEGORY_ID = {c["name"]: c["id"] for c in CATEGORIES}


@dataclass(frozen=True)
class Source:
    name: str
    dataset_id: int
    weight: float                   # share of the images
    cameras: tuple                  # ((W, H, f), ...) with equal probability
    categories: tuple
    objects: tuple                  # (min, max) objects per image
    depth_m: tuple                  # (min, max) centre depth; object-centric sources pick it from the box size
    camera_height_m: float | None   # objects stand on a floor this far below the camera (None: object-centric)
    pitch_deg: tuple                # (min, max) object pitch seen from the camera
    missing_tight: float            # share of objects without bbox2D_tight (as ARKitScenes/nuScenes/Objectron)
    lidar: bool
    segmentation: bool
    ground_rgb: tuple
    sky_rgb: tuple


SOURCES = (
    Source("SynKITTI", 101, 0.25, ((1242, 375, 721.5),), ("car", "pedestrian", "cyclist", "van", "truck", "dontcare"),
           (2, 6), (8.0, 40.0), 1.65, (-3.0, 3.0), 0.0, True, False, (90, 90, 85), (170, 190, 215)),
    Source("SynNuScenes", 102, 0.25, ((1600, 900, 1266.4),),
           ("car", "pedestrian", "truck", "bus", "traffic cone", "barrier", "motorcycle"),
           (2, 6), (8.0, 40.0), 1.5, (-3.0, 3.0), 0.35, True, False, (80, 82, 80), (150, 160, 175)),
    Source("SynSUNRGBD", 103, 0.3, ((640, 480, 518.9), (730, 530, 529.5)),
           ("chair", "table", "sofa", "bed", "cabinet", "night stand", "bookcase", "box", "lamp"),
           (2, 5), (2.8, 8.0), 1.3, (-5.0, 12.0), 0.0, False, True, (120, 100, 80), (200, 195, 185)),
    Source("SynObjectron", 104, 0.2, ((480, 640, 590.0), (1440, 1920, 1708.0)),
           ("cup", "bottle", "laptop", "shoes", "cereal box", "camera", "chair"),
           (1, 2), (0.0, 0.0), None, (15.0, 35.0), 0.3, False, False, (150, 140, 130), (190, 185, 180)),
)

# Faces of the Omni3D vertex order (v0..v3 near face z = -w/2, v4..v7 far face) with outward normals
# in the object frame.
FACES = (((0, 1, 2, 3), (0, 0, -1)), ((4, 5, 6, 7), (0, 0, 1)), ((0, 1, 5, 4), (0, -1, 0)),
         ((3, 2, 6, 7), (0, 1, 0)), ((0, 3, 7, 4), (-1, 0, 0)), ((1, 2, 6, 5), (1, 0, 0)))
LIGHT = np.array([-0.4, -0.8, -0.45]) / np.linalg.norm([-0.4, -0.8, -0.45])   # from above-left-front
UNIT_BOX = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                     [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]], dtype=np.float64) / 2


@dataclass
class SynthConfig:
    images: int = 1000
    seed: int = 0
    jpeg_quality: int = 90


def cuboid_corners(center_cam, dimensions, R_cam) -> np.ndarray:
    """Omni3D `bbox3D_cam` (8, 3): R·[x, y, z] + centre with x = ±l/2, y = ±h/2, z = ±w/2 from dimensions [w, h, l]."""
    w, h, length = dimensions
    local = UNIT_BOX * np.array([length, h, w])
    return local @ np.asarray(R_cam).T + np.asarray(center_cam)


def rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Object-to-camera rotation: yaw about the camera's down axis y, then pitch about x, roll about z."""
    cy, sy = math.cos(yaw), math.sin(yaw)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cr, sr = math.cos(roll), math.sin(roll)
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    Rz = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return Rx @ Ry @ Rz


class _Textures:
    """Fine noise texture (a positive and a negative part), tiled once per image size and reused."""

    def __init__(self, seed: int):
        rng = np.random.default_rng([seed, 7])
        noise = rng.normal(0, 9, (128, 128, 1))
        self.tiles = [np.clip(sign * noise, 0, 255).astype(np.uint8).repeat(3, axis=2) for sign in (1, -1)]
        self._cache: dict = {}

    def get(self, w: int, h: int) -> list:
        if (w, h) not in self._cache:
            reps = (h // 128 + 1, w // 128 + 1, 1)
            self._cache[(w, h)] = [np.ascontiguousarray(np.tile(t, reps)[:h, :w]) for t in self.tiles]
        return self._cache[(w, h)]


def _background(rng, src: Source, w: int, h: int, horizon: float, textures: _Textures) -> np.ndarray:
    """Sky/ground split at the horizon plus low-frequency blobs and a fixed fine texture.

    Built at 1/8 resolution and upsampled in uint8, so large images cost little.
    """
    hs, ws = max(h // 8, 2), max(w // 8, 2)
    rows = (np.arange(hs, dtype=np.float32)[:, None, None] + 0.5) * (h / hs)
    sky, ground = np.array(src.sky_rgb, np.float32), np.array(src.ground_rgb, np.float32)
    t = np.clip((rows - horizon) / max(h * 0.03, 1.0) + 0.5, 0, 1)
    blobs = rng.normal(0, 22, (max(h // 48, 2), max(w // 48, 2), 3)).astype(np.float32)
    small = sky * (1 - t) + ground * t + cv2.resize(blobs, (ws, hs), interpolation=cv2.INTER_LINEAR)
    image = cv2.resize(np.clip(small, 0, 255).astype(np.uint8), (w, h), interpolation=cv2.INTER_LINEAR)
    plus, minus = textures.get(w, h)
    cv2.add(image, plus, dst=image)
    cv2.subtract(image, minus, dst=image)
    return image


def _place(rng, src: Source, W: int, H: int, f: float, cx: float, cy: float, category: str):
    """Centre (camera frame), dimensions [w, h, l] and R_cam of one object."""
    base = np.array(CATEGORY_DIMS[category])
    dims = base * rng.uniform(0.8, 1.25, 3)
    yaw = rng.uniform(-math.pi, math.pi)
    pitch = math.radians(rng.uniform(*src.pitch_deg))
    roll = math.radians(rng.uniform(-2.0, 2.0))
    if src.camera_height_m is None:
        # Object-centric: one object filling a good part of the frame near the centre.
        diag = float(np.linalg.norm(dims))
        z = f * diag / (rng.uniform(0.35, 0.75) * min(W, H))
        u = cx + rng.uniform(-0.15, 0.15) * W
        v = cy + rng.uniform(-0.15, 0.15) * H
        center = np.array([(u - cx) * z / f, (v - cy) * z / f, z])
    else:
        z = rng.uniform(*src.depth_m)
        # Most objects inside the frame, some cut by its border (dropped by the quality filter).
        u = (rng.uniform(0.05, 0.95) if rng.random() < 0.85 else rng.uniform(-0.2, 1.2)) * W
        x = (u - cx) * z / f
        lift = rng.uniform(0.0, 0.8) if src.name == "SynSUNRGBD" and rng.random() < 0.25 else 0.0
        center = np.array([x, src.camera_height_m - dims[1] / 2 - lift, z])
    if rng.random() < 0.03:                                            # behind the camera
        center = center * np.array([1, 1, -1])
    return center, dims, rotation(yaw, pitch, roll)


def _shade(color: np.ndarray, normal_cam: np.ndarray) -> tuple:
    lambert = max(0.0, float(-normal_cam @ LIGHT))
    return tuple(float(c) for c in np.clip(color * (0.45 + 0.75 * lambert), 0, 255))


def _object_colors(category: str, jitter_u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body and top colour (RGB floats) of one object: its category's, moved by `jitter_u` (3 uniforms in [0, 1))."""
    look = LOOKS[category]
    shift = (np.asarray(jitter_u) * 2.0 - 1.0) * JITTER
    return (np.clip(np.array(look.body_rgb, np.float64) + shift, 0, 255),
            np.clip(np.array(look.top_rgb, np.float64) + shift, 0, 255))


def _pattern_segments(face_uv: np.ndarray, face_index: int, look: Look) -> list[tuple[np.ndarray, np.ndarray]]:
    """The pattern's lines on one face, as (start, end) pixel pairs, evenly spaced in the face's own frame.

    `face_uv` (4, 2) are the face's projected corners in FACES order. The face's 3D edges 0-1 and 3-2 run
    along one object axis, 0-3 and 1-2 along the other; lines are interpolated between opposite edges in
    the object frame before projection, so perspective is kept up to the (small) non-linearity of the
    projection along an edge."""
    if look.pattern == "plain" or face_index in TOP_FACES:
        return []
    a, b, c, d = face_uv if face_index not in END_FACES else face_uv[[0, 3, 2, 1]]
    # Now edge a-b runs along the length (x) or the width (z), a-d along the height (y).
    across_height = look.pattern in ("bands", "grid")
    across_length = look.pattern in ("ribs", "grid")
    segments = []
    for k in range(1, look.lines + 1):
        t = k / (look.lines + 1)
        if across_height:
            segments.append((a + (d - a) * t, b + (c - b) * t))
        if across_length:
            segments.append((a + (b - a) * t, d + (c - d) * t))
    return segments


def _render_image(rng, src: Source, textures: _Textures):
    """One image: (BGR uint8, image record without id/file_path, object list)."""
    W, H, f0 = src.cameras[int(rng.integers(len(src.cameras)))]
    f = float(np.clip(f0 * rng.uniform(0.98, 1.02), 518.0, 1708.0))   # Omni3D's range of focal lengths
    cx, cy = W / 2 + rng.uniform(-0.02, 0.02) * W, H / 2 + rng.uniform(-0.02, 0.02) * H
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    horizon = cy if src.camera_height_m is not None else -1.0
    image = _background(rng, src, W, H, horizon, textures)
    n_obj = int(rng.integers(src.objects[0], src.objects[1] + 1))
    objects = []
    for _ in range(n_obj):
        category = str(rng.choice([c for c in src.categories if c != "dontcare"]))
        if "dontcare" in src.categories and rng.random() < 0.04:
            category = "dontcare"                          # KITTI's ignore regions, dropped by name
        center, dims, R = _place(rng, src, W, H, f, cx, cy, category)
        objects.append({"category": category, "center": center, "dims": dims, "R": R,
                        "corners": cuboid_corners(center, dims, R),
                        "colors": _object_colors(category, rng.random(3))})
    ids = np.zeros((H, W), dtype=np.uint8)
    for k in sorted(range(len(objects)), key=lambda i: -objects[i]["center"][2]):   # far to near
        obj = objects[k]
        if obj["corners"][:, 2].min() < 0.05:
            continue                                       # crosses the camera plane: not drawable
        uv = obj["corners"] @ K.T
        uv = uv[:, :2] / uv[:, 2:]
        pts = np.round(uv * 16).astype(np.int32)
        look, (body, top) = LOOKS[obj["category"]], obj["colors"]
        for f_i, (face, normal) in enumerate(FACES):
            n_cam = obj["R"] @ np.array(normal, dtype=np.float64)
            if n_cam @ obj["corners"][list(face)].mean(axis=0) >= 0:
                continue                                   # faces away from the camera
            poly = pts[list(face)]
            cv2.fillConvexPoly(image, poly, _shade(top if f_i in TOP_FACES else body, n_cam)[::-1], cv2.LINE_AA,
                               shift=4)
            cv2.fillConvexPoly(ids, poly, k + 1, cv2.LINE_8, shift=4)
            line_bgr = _shade(top, n_cam)[::-1]
            for p0, p1 in _pattern_segments(uv[list(face)], f_i, look):
                cv2.line(image, tuple(np.round(p0 * 16).astype(int)), tuple(np.round(p1 * 16).astype(int)),
                         line_bgr, 2, cv2.LINE_AA, shift=4)
            cv2.polylines(image, [poly], True, (20, 20, 20), 1, cv2.LINE_AA, shift=4)
        obj["uv"] = uv
    return image, K, (W, H), objects, ids


def _annotation(src: Source, rng, obj: dict, k: int, ids: np.ndarray, K: np.ndarray, W: int, H: int) -> dict:
    corners = obj["corners"]
    z = corners[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = corners @ K.T
        uv = uv[:, :2] / uv[:, 2:]
    behind = bool(obj["center"][2] < 0)
    proj, trunc_box, tight = [-1.0] * 4, [-1.0] * 4, [-1.0] * 4
    truncation, visibility, visible_px = -1.0, -1.0, 0
    if (z > 0).all():
        proj = [float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max())]
        x1, y1 = max(proj[0], 0.0), max(proj[1], 0.0)
        x2, y2 = min(proj[2], float(W)), min(proj[3], float(H))
        truncation = 1.0
        if x2 > x1 and y2 > y1:
            trunc_box = [x1, y1, x2, y2]
            proj_area = (proj[2] - proj[0]) * (proj[3] - proj[1])
            truncation = float(np.clip(1 - (x2 - x1) * (y2 - y1) / max(proj_area, 1e-9), 0, 1))
            # The visible mask: this object's pixels in the id buffer, after occlusion.
            region = ids[int(y1):int(math.ceil(y2)), int(x1):int(math.ceil(x2))] == k + 1
            cols, rows = np.flatnonzero(region.any(axis=0)), np.flatnonzero(region.any(axis=1))
            visible_px = int(region.sum())
            hull = cv2.convexHull(uv.astype(np.float32))
            rect = np.array([[0, 0], [W, 0], [W, H], [0, H]], dtype=np.float32)
            inside_area, _ = cv2.intersectConvexConvex(hull, rect)
            visibility = float(np.clip(visible_px / max(inside_area, 1.0), 0, 1))
            if len(cols):
                tight = [float(int(x1) + cols[0]), float(int(y1) + rows[0]),
                         float(int(x1) + cols[-1] + 1), float(int(y1) + rows[-1] + 1)]
    if src.missing_tight and rng.random() < src.missing_tight:
        tight = [-1.0] * 4
    # Returns fall off with distance; a fully occluded object gets none (and is dropped).
    lidar = int(visible_px * 20 / max(obj["center"][2], 1.0) ** 2) if src.lidar else -1
    return {
        "category_name": obj["category"], "category_id": CATEGORY_ID[obj["category"]],
        "valid3D": bool(rng.random() > 0.01),
        "bbox2D_tight": tight, "bbox2D_proj": proj, "bbox2D_trunc": trunc_box,
        "bbox3D_cam": corners.tolist(), "center_cam": obj["center"].tolist(),
        "dimensions": obj["dims"].tolist(), "R_cam": obj["R"].tolist(),
        "behind_camera": behind, "visibility": visibility, "truncation": truncation,
        "segmentation_pts": visible_px if src.segmentation else -1,
        "lidar_pts": lidar,
        "depth_error": float(rng.choice([rng.uniform(0.0, 0.3), 0.7], p=[0.97, 0.03])) if src.segmentation else -1,
    }


def _split_of(r: float) -> str:
    acc = 0.0
    for name, share in SPLIT_SHARES:
        acc += share
        if r < acc:
            return name
    return SPLIT_SHARES[-1][0]


# image_id is dataset_id * 1_000_000 + the image's index: more images would repeat ids
MAX_IMAGES = 1_000_000


def check_config(cfg: SynthConfig) -> None:
    """One line for a setting out of range, before anything is written or allocated."""
    if not 1 <= cfg.images <= MAX_IMAGES:
        raise MocaError(f"--images must be between 1 and {MAX_IMAGES:,} (image ids are unique up to there), "
                        f"got {cfg.images:,}")
    if not 0 <= cfg.seed < 2 ** 63:
        raise MocaError(f"--seed must be between 0 and 2**63 - 1, got {cfg.seed}")
    if not 1 <= cfg.jpeg_quality <= 100:
        raise MocaError(f"jpeg_quality must be between 1 and 100, got {cfg.jpeg_quality}")


def write_synth(cfg: SynthConfig, out: Path, overwrite: bool = False) -> dict:
    """Write `cfg.images` images and the Omni3D JSONs under `out`; returns per-file counts."""
    out = Path(out)
    check_config(cfg)
    with publish_dir(out, overwrite) as tmp:
        counts = _write(cfg, tmp)
    log(f"synth: {cfg.images} images, {sum(c['annotations'] for c in counts.values())} annotations -> {out}")
    return counts


def _write(cfg: SynthConfig, root: Path) -> dict:
    rng = np.random.default_rng([cfg.seed, 0])
    weights = np.array([s.weight for s in SOURCES])
    plan = rng.choice(len(SOURCES), size=cfg.images, p=weights / weights.sum())
    splits = [_split_of(r) for r in rng.random(cfg.images)]
    textures = _Textures(cfg.seed)
    files: dict = {}
    ann_id = 0
    (root / OMNI3D_DIR).mkdir(parents=True)
    with progress_bar(cfg.images, "synth", unit="images") as bar:
        for i in range(cfg.images):
            src, split = SOURCES[plan[i]], splits[i]
            img_rng = np.random.default_rng([cfg.seed, 1, i])    # each image depends only on (seed, i)
            image, K, (W, H), objects, ids = _render_image(img_rng, src, textures)
            file_path = f"{src.name}/images/{split}/{i:06d}.jpg"
            (root / file_path).parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(root / file_path), image, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality]):
                raise MocaError(f"{root / file_path}: cannot write image")
            entry = files.setdefault((src.name, split), {"images": [], "annotations": [], "source": src})
            image_id = src.dataset_id * 1_000_000 + i
            entry["images"].append({"id": image_id, "dataset_id": src.dataset_id, "width": W, "height": H,
                                    "file_path": file_path, "K": K.tolist(), "src_90_rotate": 0,
                                    "src_flagged": False})
            for k, obj in enumerate(objects):
                ann = _annotation(src, img_rng, obj, k, ids, K, W, H)
                ann_id += 1
                entry["annotations"].append({"id": ann_id, "image_id": image_id, **ann})
            bar.advance(1)
    counts = {}
    for (name, split), entry in sorted(files.items()):
        src = entry["source"]
        data = {"info": {"id": f"{name}_{split}", "source": src.dataset_id, "name": name, "split": split,
                         "version": "synth-2", "url": "", "seed": cfg.seed},
                "images": entry["images"], "categories": CATEGORIES, "annotations": entry["annotations"]}
        write_json(root / OMNI3D_DIR / f"{name}_{split}.json", data, indent=None)
        counts[f"{name}_{split}"] = {"images": len(entry["images"]), "annotations": len(entry["annotations"])}
    stats = {"categories": CATEGORIES, "files": counts}
    write_json(root / OMNI3D_DIR / "stats.json", stats)
    return counts
