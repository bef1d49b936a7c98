"""Omni3D annotation JSONs: find, parse, validate structure and types, index, and turn into columns.

Accepts raw Omni3D files and the reference pipeline's MoCA3D-format files (the same JSON with
`projected_corners` / `depth` / `quality` added; those are recomputed from `bbox3D_cam`).
A structural fault (unreadable JSON, missing sections, wrong types, bad K or `bbox3D_cam`,
duplicate ids) is a MocaError naming the file, record and field; nothing downstream runs.
"""

from __future__ import annotations

import contextlib
import gc
import io
import itertools
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import orjson
from pycocotools.coco import COCO

from ..errors import MocaError, where

SPLITS = ("train", "val", "test")
FILE_NAME = re.compile(r"^(?P<source>.+)_(?P<split>train|val|test)\.json$")

_chain = itertools.chain.from_iterable


@contextlib.contextmanager
def no_gc():
    # Building millions of small containers triggers repeated full collections that find nothing.
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def find_json_files(paths) -> list[Path]:
    """`--omni3d` arguments (files, or folders holding `<Source>_<split>.json`) -> JSON files, in order."""
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = sorted(f for f in p.iterdir()
                           if f.is_file() and FILE_NAME.match(f.name) and not f.name.endswith("stats.json"))
            if not found:
                raise MocaError(f"{p}: no <Source>_<split>.json files in this folder (e.g. KITTI_train.json)")
            out.extend(found)
        elif p.is_file():
            out.append(p)
        else:
            raise MocaError(f"{p}: not found (--omni3d takes Omni3D JSON files or folders of them)")
    seen, unique = set(), []
    for p in out:
        if p.resolve() not in seen:
            seen.add(p.resolve())
            unique.append(p)
    return unique


@dataclass
class Annotations:
    """One column per annotation field (N rows), in file order. -1 marks 'not available' as Omni3D does."""

    ann_id: np.ndarray          # (N,) int64
    image_id: np.ndarray        # (N,) int64
    category_name: np.ndarray   # (N,) str
    valid3D: np.ndarray         # (N,) bool (missing = True)
    behind_camera: np.ndarray   # (N,) bool (missing = False)
    bbox3d_cam: np.ndarray      # (N, 8, 3) float64, metres, Omni3D vertex order
    center_cam: np.ndarray      # (N, 3)
    dimensions: np.ndarray      # (N, 3) w, h, l
    tight_px: np.ndarray        # (N, 4) x1, y1, x2, y2; -1 where missing
    has_tight: np.ndarray       # (N,) bool: present, 4 values, none < 0
    lidar_pts: np.ndarray       # (N,) float64
    segmentation_pts: np.ndarray
    depth_error: np.ndarray
    truncation: np.ndarray
    visibility: np.ndarray

    def __len__(self) -> int:
        return int(self.ann_id.shape[0])


@dataclass
class Images:
    """The file's image table (I rows)."""

    image_id: np.ndarray        # (I,) int64
    width: np.ndarray           # (I,) int64
    height: np.ndarray
    K: np.ndarray               # (I, 3, 3) float64
    file_path: list


@dataclass
class Omni3DFile:
    path: Path
    source: str
    split: str
    data: dict                  # the parsed JSON, untouched
    images: Images
    annotations: Annotations
    coco: COCO                  # pycocotools index over images and annotations

    @property
    def name(self) -> str:
        return f"{self.source}_{self.split}"


def _short(value, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _record(items: list, i: int, kind: str) -> str:
    item = items[i]
    rid = item.get("id") if isinstance(item, dict) else None
    return f"{kind} {rid}" if isinstance(rid, int) and not isinstance(rid, bool) else f"{kind} #{i}"


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _is_matrix(x, rows: int, cols: int | None) -> bool:
    if not isinstance(x, list) or len(x) != rows:
        return False
    if cols is None:
        return all(_is_number(v) for v in x)
    return all(isinstance(r, list) and len(r) == cols and all(_is_number(v) for v in r) for r in x)


def _fail(path, items, kind, field, expected, check, optional=False) -> None:
    """Name the first record whose `field` fails `check` (only runs once a column is known bad)."""
    for i, item in enumerate(items):
        if field not in item:
            if optional:
                continue
            raise MocaError(f"{where(path, _record(items, i, kind), field)} is missing (must be {expected})")
        value = item.get(field)
        if not check(value):
            raise MocaError(f"{where(path, _record(items, i, kind), field)} must be {expected}, got {_short(value)}")
    raise MocaError(f"{where(path, None, field)} must be {expected} in every {kind}")


def _vectors(path, items, kind, field, rows, cols, finite=True) -> np.ndarray:
    """A required numeric (rows,) or (rows, cols) field of every record -> (N, rows[, cols]) float64."""
    col = [item.get(field) for item in items]
    shape = (len(col), rows) if cols is None else (len(col), rows, cols)
    desc = f"a list of {rows} numbers" if cols is None else f"a list of {rows} lists of {cols} numbers ({rows}x{cols})"
    check = lambda v: _is_matrix(v, rows, cols)  # noqa: E731
    try:
        if set(map(type, col)) - {list} or set(map(len, col)) - {rows}:
            raise ValueError
        flat = col if cols is None else list(_chain(col))
        if cols is not None and (set(map(type, flat)) - {list} or set(map(len, flat)) - {cols}):
            raise ValueError
        values = list(_chain(flat))
        if set(map(type, values)) - {float, int}:
            raise ValueError
        arr = np.fromiter(values, dtype=np.float64, count=len(values)).reshape(shape)
    except (ValueError, TypeError):
        _fail(path, items, kind, field, desc, check)
    if finite and not np.isfinite(arr).all():
        bad = int(np.flatnonzero(~np.isfinite(arr.reshape(len(col), -1)).all(axis=1))[0])
        raise MocaError(f"{where(path, _record(items, bad, kind), field)} must be finite, got {_short(col[bad])}")
    return arr


def _scalars(path, items, kind, field, default, allowed: str, expected: str, required=False) -> np.ndarray:
    """A scalar field -> (N,) array; `allowed`: 'b' booleans, 'iu' integers, 'iuf' numbers; missing -> default."""
    if required:
        missing = [i for i, item in enumerate(items) if field not in item][:1]
        if missing:
            raise MocaError(f"{where(path, _record(items, missing[0], kind), field)} is missing")
    col = [item.get(field, default) for item in items]
    if not col:
        return np.zeros(0, dtype=np.float64 if "f" in allowed else np.int64)
    types = set(map(type, col))
    ok_types = {"b": {bool}, "iu": {int}, "iuf": {int, float}}[allowed]
    if not types <= ok_types:
        check = lambda v: type(v) in ok_types  # noqa: E731
        _fail(path, items, kind, field, expected, check, optional=not required)
    return np.array(col)


def _check_unique(path, ids: np.ndarray, items: list, kind: str) -> None:
    order = np.argsort(ids, kind="stable")
    dup = np.flatnonzero(ids[order][1:] == ids[order][:-1])
    if dup.size:
        first = int(order[dup[0] + 1])
        raise MocaError(f"{where(path, _record(items, first, kind), 'id')} duplicates an earlier {kind}; "
                        "ids must be unique")


def _source_split(path: Path, data: dict) -> tuple[str, str]:
    m = FILE_NAME.match(path.name)
    if m:
        return m["source"], m["split"]
    info = data.get("info")
    info = info[0] if isinstance(info, list) and info else info
    if isinstance(info, dict) and isinstance(info.get("name"), str) and info.get("split") in SPLITS:
        return info["name"], info["split"]
    raise MocaError(f"{path}: cannot tell its source and split; name it <Source>_<split>.json "
                    f"(split one of {', '.join(SPLITS)}) or set info.name and info.split")


def parse_json(path: Path) -> dict:
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise MocaError(f"{path}: cannot read ({exc.strerror})") from None
    try:
        with no_gc():
            data = orjson.loads(raw)
    except orjson.JSONDecodeError:
        # Python's json writes NaN/Infinity, which orjson rejects; the standard parser reads them.
        try:
            with no_gc():
                data = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            where_ = f" at line {exc.lineno} column {exc.colno}" if isinstance(exc, json.JSONDecodeError) else ""
            msg = exc.msg if isinstance(exc, json.JSONDecodeError) else "not UTF-8 text"
            raise MocaError(f"{path}: not valid JSON ({msg}{where_}); "
                            f"the file is truncated or not an Omni3D annotation file") from None
    if not isinstance(data, dict):
        raise MocaError(f"{path}: not an Omni3D annotation file "
                        "(top level must be an object with 'images' and 'annotations')")
    return data


def _images(path, images: list) -> Images:
    if not all(type(im) is dict for im in images):
        i = next(i for i, im in enumerate(images) if type(im) is not dict)
        raise MocaError(f"{where(path, f'image #{i}')} must be an object, got {_short(images[i])}")
    kind = "image"
    image_id = _scalars(path, images, kind, "id", None, "iu", "an integer", required=True).astype(np.int64)
    _check_unique(path, image_id, images, kind)
    width = _scalars(path, images, kind, "width", None, "iu", "a positive integer", required=True).astype(np.int64)
    height = _scalars(path, images, kind, "height", None, "iu", "a positive integer", required=True).astype(np.int64)
    for field, arr in (("width", width), ("height", height)):
        if arr.size and arr.min() <= 0:
            i = int(np.argmin(arr))
            raise MocaError(f"{where(path, _record(images, i, kind), field)} must be a positive integer, got {arr[i]}")
    K = _vectors(path, images, kind, "K", 3, 3)
    file_path = [im.get("file_path") for im in images]
    if not all(type(p) is str and p for p in file_path):
        _fail(path, images, kind, "file_path", "a non-empty string", lambda v: isinstance(v, str) and bool(v))
    return Images(image_id, width, height, K, file_path)


def _tight_boxes(path, anns: list) -> tuple[np.ndarray, np.ndarray]:
    """bbox2D_tight -> (N, 4) with -1 rows where absent or not 4 long, and the has-box mask."""
    missing = [-1.0, -1.0, -1.0, -1.0]
    col = [a.get("bbox2D_tight") for a in anns]
    col = [b if type(b) is list and len(b) == 4 else missing for b in col]
    values = list(_chain(col))
    if set(map(type, values)) - {int, float}:
        _fail(path, anns, "annotation", "bbox2D_tight", "4 numbers x1, y1, x2, y2 (or [-1, -1, -1, -1])",
              lambda b: not (isinstance(b, list) and len(b) == 4) or all(_is_number(v) for v in b), optional=True)
    arr = np.fromiter(values, dtype=np.float64, count=len(values)).reshape(len(col), 4)
    has = (arr >= 0).all(axis=1) & np.isfinite(arr).all(axis=1)
    return arr, has


def _annotations(path, anns: list) -> Annotations:
    if not all(type(a) is dict for a in anns):
        i = next(i for i, a in enumerate(anns) if type(a) is not dict)
        raise MocaError(f"{where(path, f'annotation #{i}')} must be an object, got {_short(anns[i])}")
    kind = "annotation"
    ann_id = _scalars(path, anns, kind, "id", None, "iu", "an integer", required=True).astype(np.int64)
    _check_unique(path, ann_id, anns, kind)
    image_id = _scalars(path, anns, kind, "image_id", None, "iu", "an integer", required=True).astype(np.int64)
    names = [a.get("category_name", "") for a in anns]
    if not all(type(n) is str for n in names):
        _fail(path, anns, kind, "category_name", "a string", lambda v: isinstance(v, str), optional=True)

    def col(field, default, allowed, expected):
        return _scalars(path, anns, kind, field, default, allowed, expected).astype(
            np.float64 if "f" in allowed else bool)

    tight, has_tight = _tight_boxes(path, anns)
    return Annotations(
        ann_id=ann_id, image_id=image_id, category_name=np.array(names, dtype=str),
        valid3D=col("valid3D", True, "b", "true or false"),
        behind_camera=col("behind_camera", False, "b", "true or false"),
        bbox3d_cam=_vectors(path, anns, kind, "bbox3D_cam", 8, 3),
        center_cam=_vectors(path, anns, kind, "center_cam", 3, None),
        dimensions=_vectors(path, anns, kind, "dimensions", 3, None),
        tight_px=tight, has_tight=has_tight,
        lidar_pts=col("lidar_pts", -1, "iuf", "a number"),
        segmentation_pts=col("segmentation_pts", -1, "iuf", "a number"),
        depth_error=col("depth_error", -1, "iuf", "a number"),
        truncation=col("truncation", -1, "iuf", "a number"),
        visibility=col("visibility", -1, "iuf", "a number"),
    )


def _index(images: list, anns: list) -> COCO:
    coco = COCO()
    coco.dataset = {"images": images, "annotations": anns}
    with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints progress lines
        coco.createIndex()
    return coco


def read_omni3d(path: Path) -> Omni3DFile:
    """Parse and validate one annotation file; the returned columns are ready for vectorised work."""
    path = Path(path)
    data = parse_json(path)
    for section in ("images", "annotations"):
        if section not in data:
            raise MocaError(f"{where(path, None, section)} is missing; not an Omni3D annotation file")
        if not isinstance(data[section], list):
            raise MocaError(f"{where(path, None, section)} must be a list, got {type(data[section]).__name__}")
    if "categories" in data and not isinstance(data["categories"], list):
        raise MocaError(f"{where(path, None, 'categories')} must be a list, got {type(data['categories']).__name__}")
    source, split = _source_split(path, data)
    with no_gc():
        images = _images(path, data["images"])
        anns = _annotations(path, data["annotations"])
        coco = _index(data["images"], data["annotations"])
    return Omni3DFile(path, source, split, data, images, anns, coco)


def dumps(data: dict) -> bytes:
    """The annotation JSON as written by prepare (compact; numpy scalars/arrays allowed)."""
    with no_gc():
        return orjson.dumps(data, option=orjson.OPT_SERIALIZE_NUMPY)
