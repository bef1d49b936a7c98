"""What every `moca3d predict` run sets up: the `predict:` recipe section (config/predict.py), the flags'
parsers and the network. The one-image path (single.py) and the many-images path (many.py) both read it."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from ...artifacts import MANIFEST, input_ref, sha256_file
from ...bounded import MAX_SMALL_BYTES, read_json, short
from ...config.predict import PredictConfig
from ...data.images import ReadLimits
from ...errors import MocaError
from ...model.backbone import checkpoint_file
from ...predictor import Predictor

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")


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
    if not isinstance(data, list):         # an empty list is a picture without boxes: no results
        raise MocaError(f"{path}: expected a JSON list of boxes [x1,y1,x2,y2] "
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


def train_run(checkpoint: Path) -> Path | None:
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


def read_limits(cfg: PredictConfig) -> ReadLimits:
    return ReadLimits(int(cfg.max_pixels), int(cfg.max_file_mb * 2 ** 20))


def load_predictor(cfg: PredictConfig, checkpoint, backbone, nhead: int | None = None) -> Predictor:
    """The network for this run (checkpoint and backbone: paths or Hub ids), with the config's checks;
    `nhead`: the head count of a checkpoint that records no config (model.nhead=N on the command line)."""
    predictor = Predictor.from_files(checkpoint, backbone, device=cfg.device or "auto", dtype=cfg.dtype,
                                     batch_size=cfg.batch_size, min_box_area_px=cfg.min_box_area_px,
                                     model_overrides={} if nhead is None else {"nhead": nhead},
                                     limits=read_limits(cfg), head_memory_mb=cfg.head_memory_mb)
    if cfg.heatmaps and predictor.model.config.head != "heatmap":
        raise MocaError(f"--heatmaps: {predictor.checkpoint} is a '{predictor.model.config.head}' model, "
                        f"which predicts no heatmaps")
    return predictor


def model_refs(predictor: Predictor, detections: Path | None) -> list[dict]:
    """The manifest's inputs every predict run shares: the checkpoint, the backbone's weights (its family's
    file) and, if given, the detections file."""
    bb = predictor.backbone
    refs = [input_ref("checkpoint", predictor.checkpoint),
            input_ref("backbone", checkpoint_file(bb.checkpoint, bb.family.name))]
    if detections is not None:
        refs.append({"role": "detections", "path": str(Path(detections).resolve()),
                     "id": "sha256:" + sha256_file(Path(detections))})
    return refs
