"""`moca3d eval --predictions DIR/predictions.jsonl`: what `predict --detections` wrote, scored as a 3D detector.

`predict` writes one line per detection (docs/predict.md); each becomes an instance of its image in
the Omni3D evaluator's format, so matching, the metrics and `--ap` run as on any Omni3D file:

* its image in the prepared split: the line's `image_id` (the detector's) when the split has that
  image, else the image whose `file_path` is the line's `file_name` or `image`, or ends one of them;
  the picture predict saw must have that image's size;
* its box in metres with that image's K, whatever camera predict assumed: metric depth = the
  network's virtual depth · f_y / H (virtual depth is Z·H/f_y), the corners unprojected and fitted
  to a cuboid as predict fits them (the principal axes: `rectify_cuboid(reference_yaw=False)`);
* `bbox` the detection's box (`box_px`), `score` and `category_id` the detector's (as COCO results
  give them, the dataset's category ids), and the free corners, on which PAG and NHD are computed;
* a line predict marked `"valid": false` (the network's output was not finite) is a dropped
  non-finite detection, counted as such.

A line that is not predict's (not JSON, a missing or malformed field, an image the split lacks,
another size) stops with one line naming the file, the line and the field.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...bounded import JSONError, iter_lines, loads_json
from ...errors import MocaError, where
from ...geometry import rectify_cuboid, unproject

# Keys of every predict line (docs/formats.md#predict); their presence on the first line tells the format.
SIGNATURE = ("boxes_in_image", "depths_virtual", "box_px", "valid")
NUMBERS = {"box_px": (4,), "corners_px": (8, 2), "depths_virtual": (8,)}


def is_predict_file(path: Path) -> bool:
    """The first non-blank line is a JSON object with predict's keys."""
    try:
        for _, raw in iter_lines(path, "predictions file"):
            if raw.strip():
                record = loads_json(raw)
                return isinstance(record, dict) and all(k in record for k in SIGNATURE)
    except (MocaError, JSONError, UnicodeDecodeError):
        return False
    return False


def _image_of(record: dict, images: dict, by_path: dict, path: Path, line: int, split: str) -> int:
    """The prepared image id of a line (module docstring)."""
    image_id = record.get("image_id")
    if isinstance(image_id, int) and not isinstance(image_id, bool) and image_id in images:
        return image_id
    for key in ("file_name", "image"):
        name = record.get(key)
        if isinstance(name, str):
            name = name.replace("\\", "/")
            for file_path, i in by_path.items():
                if name == file_path or name.endswith("/" + file_path) or file_path.endswith("/" + name):
                    return i
    raise MocaError(f"{where(path, f'line {line}', 'image_id')}: no image of split '{split}' has image_id "
                    f"{image_id!r} or a file_path matching file_name {record.get('file_name')!r}; score predict's "
                    f"output against the prepared artifact and split its pictures come from")


def _numbers(record: dict, key: str, path: Path, line: int) -> np.ndarray:
    shape = NUMBERS[key]
    try:
        value = np.asarray(record.get(key), dtype=np.float64)
    except (TypeError, ValueError):
        value = None
    if value is None or value.shape != shape or not np.isfinite(value).all():
        raise MocaError(f"{where(path, f'line {line}', key)}: expected {' × '.join(map(str, shape))} finite numbers")
    return value


def _parse(raw: bytes, path: Path, line: int) -> dict:
    try:
        record = loads_json(raw, allow_nan=False)
    except (JSONError, UnicodeDecodeError) as exc:
        raise MocaError(f"{where(path, f'line {line}')}: not valid JSON ({getattr(exc, 'msg', exc)})") from None
    if not isinstance(record, dict) or not all(k in record for k in SIGNATURE):
        raise MocaError(f"{where(path, f'line {line}')}: not a line of moca3d predict's predictions.jsonl "
                        f"(it has {', '.join(SIGNATURE)})")
    if not isinstance(record["valid"], bool):
        raise MocaError(f"{where(path, f'line {line}', 'valid')}: expected true or false")
    for key in ("score", "category_id"):
        value = record.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                                  or (key == "category_id" and not isinstance(value, int))):
            raise MocaError(f"{where(path, f'line {line}', key)}: expected a number or null, got {value!r}")
    return record


def predict_entries(path: Path, images: dict[int, dict], split: str) -> list[dict]:
    """predict's lines -> the Omni3D evaluator's list, one entry per image with a line (module docstring);
    `images`: the split's image records by id (`split_index`)."""
    by_path = {str(im.get("file_path", "")).replace("\\", "/"): i for i, im in images.items()}
    rows = []
    for n, raw in iter_lines(path, "predictions file"):
        if not raw.strip():
            continue
        record = _parse(raw, path, n)
        image = _image_of(record, images, by_path, path, n, split)
        im = images[image]
        if (record.get("width"), record.get("height")) != (im["width"], im["height"]):
            raise MocaError(f"{where(path, f'line {n}', 'width')}: predict saw a {record.get('width')}×"
                            f"{record.get('height')} picture, image {image} of split '{split}' is {im['width']}×"
                            f"{im['height']}; its corners are in another picture's pixels")
        valid = record["valid"]
        rows.append((record, image, _numbers(record, "box_px", path, n),
                     _numbers(record, "corners_px", path, n) if valid else np.full((8, 2), np.nan),
                     _numbers(record, "depths_virtual", path, n) if valid else np.full(8, np.nan)))
    if not rows:
        raise MocaError(f"{path}: no predictions (an empty predictions.jsonl)")
    return _entries(rows, images)


def _entries(rows: list, images: dict) -> list[dict]:
    """(record, image id, box_px, corners_px, virtual depths) per line -> the evaluator's list."""
    image_ids = [r[1] for r in rows]
    K = np.array([images[i]["K"] for i in image_ids], dtype=np.float64).reshape(-1, 3, 3)
    height = np.array([images[i]["height"] for i in image_ids], dtype=np.float64)
    corners = np.stack([r[3] for r in rows])
    depth_m = np.stack([r[4] for r in rows]) * (K[:, 1, 1] / height)[:, None]
    box = np.full((len(rows), 8, 3), np.nan)
    ok = np.isfinite(corners).all(axis=(1, 2)) & np.isfinite(depth_m).all(axis=1)
    if ok.any():
        box[ok] = rectify_cuboid(unproject(corners[ok], depth_m[ok], K[ok]), reference_yaw=False)
    entries: dict[int, dict] = {}
    for k, (record, image, box_px, _, _) in enumerate(rows):
        im = images[image]
        entry = entries.setdefault(image, {"image_id": image, "K": K[k].tolist(), "width": im["width"],
                                           "height": im["height"], "instances": []})
        inst = {"image_id": image, "bbox": [box_px[0], box_px[1], box_px[2] - box_px[0], box_px[3] - box_px[1]],
                "score": 1.0 if record.get("score") is None else float(record["score"]),
                "depth": float(np.mean(box[k][:, 2])), "bbox3D": box[k], "corners_px": corners[k],
                "depths_m": depth_m[k]}
        if record.get("category_id") is not None:
            inst["category_id"] = record["category_id"]
        entry["instances"].append(inst)
    return list(entries.values())
