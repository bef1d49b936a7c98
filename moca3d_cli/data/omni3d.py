"""Omni3D annotation JSONs: find, parse, validate structure and types, index, and turn into columns.

Accepts raw Omni3D files and the reference pipeline's MoCA3D-format files (the same JSON with
`projected_corners` / `depth` / `quality` added; those are recomputed from `bbox3D_cam`).
A structural fault (not JSON, missing tables, records that are not objects, ids that are not
integers or not unique, K not 3x3 numbers, `bbox3D_cam` not 8x3 numbers) is a MocaError naming the
file, record and field; nothing downstream runs. Any other value is read as Omni3D means it (-1 or
null = not available, 1242.0 = 1242), and one that cannot be judged (wrong type, not finite) marks
its annotation, or every annotation of its image, in `faults` for a counted drop.
"""

from __future__ import annotations

import contextlib
import functools
import gc
import io
import itertools
import math
import operator
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import orjson

from ..bounded import JSONError, loads_json, read_bytes, short
from ..errors import MocaError, where

if TYPE_CHECKING:
    from pycocotools.coco import COCO

SPLITS = ("train", "val", "test")
FILE_NAME = re.compile(r"^(?P<source>.+)_(?P<split>train|val|test)\.json$")
# A source name that is one safe file name (info.name; a file's own name is one already).
SOURCE_NAME = re.compile(r"[\w\-][\w\-. ]{0,199}")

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
    """One column per annotation field (N rows), in file order. -1 marks 'not available' as Omni3D does.

    `faults` maps a drop reason (`bad_<field>`, filters.REASONS) to the (N,) rows whose value of that
    field cannot be judged (wrong type, not finite); those rows hold a placeholder in the column.
    """

    ann_id: np.ndarray          # (N,) int64
    image_id: np.ndarray        # (N,) int64
    category_name: np.ndarray   # (N,) str
    valid3D: np.ndarray         # (N,) bool (missing or -1/null = True)
    behind_camera: np.ndarray   # (N,) bool (missing or -1/null = False)
    bbox3d_cam: np.ndarray      # (N, 8, 3) float64, metres, Omni3D vertex order
    center_cam: np.ndarray      # (N, 3)
    dimensions: np.ndarray      # (N, 3) w, h, l
    tight_px: np.ndarray        # (N, 4) x1, y1, x2, y2; -1 where missing
    has_tight: np.ndarray       # (N,) bool: 4 numbers, none < 0
    lidar_pts: np.ndarray       # (N,) float64
    segmentation_pts: np.ndarray
    depth_error: np.ndarray
    truncation: np.ndarray
    visibility: np.ndarray
    faults: dict                # reason -> (N,) bool

    def __len__(self) -> int:
        return int(self.ann_id.shape[0])


@dataclass
class Images:
    """The file's image table (I rows); `faults` as in Annotations, per image (width 1 etc. as placeholders)."""

    image_id: np.ndarray        # (I,) int64
    width: np.ndarray           # (I,) int64
    height: np.ndarray
    K: np.ndarray               # (I, 3, 3) float64, non-finite entries kept (the filters judge them)
    file_path: list
    faults: dict                # reason -> (I,) bool


@dataclass
class Omni3DFile:
    path: Path
    source: str
    split: str
    data: dict                  # the parsed JSON, untouched
    images: Images
    annotations: Annotations

    @property
    def name(self) -> str:
        return f"{self.source}_{self.split}"

    @functools.cached_property
    def coco(self) -> COCO:
        """pycocotools index over images and annotations (built on first use: only SAM2 completion needs it)."""
        return _index(self.data["images"], self.data["annotations"])


def _record(items: list, i: int, kind: str) -> str:
    item = items[i]
    rid = item.get("id") if isinstance(item, dict) else None
    if type(rid) is float and rid.is_integer():
        rid = int(rid)
    return f"{kind} {rid}" if type(rid) is int else f"{kind} #{i}"


# Fast paths check a whole column's Python types at once (one set per pass); only a column holding an
# odd value takes the record-by-record path, which also finds the rows to drop or the record to name.
_NUMBER = {int, float}


def _all_numbers(values: list) -> bool:
    """Every value an int or a float (not a bool): counting type objects is quicker than a set of them."""
    types = list(map(type, values))
    n_float = types.count(float)
    return n_float == len(types) or n_float + types.count(int) == len(types)


def _column(items: list, field: str, default) -> list:
    try:    # itemgetter runs in C, quicker than a .get() per record; a field absent somewhere takes the .get path
        return list(map(operator.itemgetter(field), items))
    except KeyError:
        return [item.get(field, default) for item in items]


def _as_float(v) -> float:
    """One JSON value of a numeric field -> float; NaN where it is not a number (bool, str, list, huge int)."""
    if type(v) in _NUMBER:
        try:
            return float(v)
        except OverflowError:
            return math.nan
    return math.nan


def _numbers(col: list, unavailable: float) -> tuple[np.ndarray, np.ndarray]:
    """An optional numeric scalar column -> (N,) float64 and its fault mask (not a number, not finite).

    null means 'not available' and reads as `unavailable` (-1), like an absent field.
    """
    arr = None
    if set(map(type, col)) <= _NUMBER:
        with contextlib.suppress(OverflowError):
            arr = np.array(col, dtype=np.float64)
    if arr is None:
        arr = np.array([unavailable if v is None else _as_float(v) for v in col], dtype=np.float64)
    bad = ~np.isfinite(arr)
    arr[bad] = unavailable
    return arr, bad


def _flags(col: list, unavailable: bool) -> tuple[np.ndarray, np.ndarray]:
    """A boolean column -> (N,) bool and its fault mask. Omni3D writes -1 where a flag is not available:
    -1 and null read as `unavailable` (the absent field's value); 0/1 as false/true; anything else is a fault."""
    if set(map(type, col)) <= {bool}:
        return np.array(col, dtype=bool), np.zeros(len(col), dtype=bool)
    value = np.full(len(col), unavailable)
    bad = np.zeros(len(col), dtype=bool)
    for i, v in enumerate(col):
        if type(v) is bool:
            value[i] = v
        elif v is None or (type(v) in _NUMBER and v == -1):
            continue
        elif type(v) in _NUMBER and v in (0, 1):
            value[i] = bool(v)
        else:
            bad[i] = True
    return value, bad


def _integers(col: list) -> tuple[np.ndarray, np.ndarray]:
    """An integer column -> (N,) int64 and the rows that are not integers (an integral float, 1242.0, is one)."""
    if set(map(type, col)) <= {int}:
        with contextlib.suppress(OverflowError):
            return np.array(col, dtype=np.int64), np.zeros(len(col), dtype=bool)
    value = np.zeros(len(col), dtype=np.int64)
    bad = np.zeros(len(col), dtype=bool)
    for i, v in enumerate(col):
        f = _as_float(v) if type(v) is float else None
        if type(v) is int and -2 ** 63 <= v < 2 ** 63:
            value[i] = v
        elif f is not None and f.is_integer() and abs(f) < 2 ** 63:
            value[i] = int(f)
        else:
            bad[i] = True
    return value, bad


def _ids(path, items: list, kind: str, field: str) -> np.ndarray:
    """A required integer identifier: the file's structure (links between tables), so a bad one stops the run."""
    col = _column(items, field, None)
    value, bad = _integers(col)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        if field not in items[i]:
            raise MocaError(f"{where(path, _record(items, i, kind), field)} is missing")
        raise MocaError(f"{where(path, _record(items, i, kind), field)} must be an integer, got {short(col[i])}")
    return value


def _vector(v, rows: int, cols: int | None):
    """One record's (rows,) or (rows, cols) numeric list -> float64 array (null entries NaN); None if misshapen."""
    if type(v) is not list or len(v) != rows:
        return None
    if cols is not None:
        if not all(type(r) is list and len(r) == cols for r in v):
            return None
        v = list(_chain(v))
    if not all(type(x) in _NUMBER or x is None for x in v):
        return None
    return np.array([math.nan if x is None else _as_float(x) for x in v], dtype=np.float64)


def _vectors(path, items, kind, field, rows, cols, structural) -> tuple[np.ndarray, np.ndarray]:
    """A numeric (rows,) or (rows, cols) field of every record -> (N, rows[, cols]) float64 and the rows
    whose values are not all finite (null entries included).

    A misshapen or non-numeric value is a structural fault (MocaError naming the record) when
    `structural`, else a fault row (all NaN) as well.
    """
    col = _column(items, field, None)
    n = len(col)
    shape = (n, rows) if cols is None else (n, rows, cols)
    arr = None
    if set(map(type, col)) <= {list} and set(map(len, col)) <= {rows}:
        flat = list(_chain(col))
        # The inner lists' own types go unchecked: a string or object of the right length yields strings below.
        if cols is None or set(map(len, flat)) <= {cols}:
            values = flat if cols is None else list(_chain(flat))
            if _all_numbers(values):
                with contextlib.suppress(OverflowError):
                    arr = np.array(values, dtype=np.float64).reshape(shape)
    if arr is None:
        arr = np.full(shape, math.nan)
        for i, v in enumerate(col):
            got = _vector(v, rows, cols)
            if got is not None:
                arr[i] = got.reshape(shape[1:])
            elif structural:
                desc = (f"a list of {rows} numbers" if cols is None
                        else f"a list of {rows} lists of {cols} numbers ({rows}x{cols})")
                state = "is missing" if field not in items[i] else f"must be {desc}, got {short(v)}"
                raise MocaError(f"{where(path, _record(items, i, kind), field)} {state}")
    return arr, ~np.isfinite(arr.reshape(n, rows * (cols or 1))).all(axis=1)   # n may be 0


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
        # the name becomes prepare's `annotations/<name>_<split>.json`: one plain file name, nothing that climbs
        if not SOURCE_NAME.fullmatch(info["name"]):
            raise MocaError(f"{where(path, None, 'info.name')} {short(info['name'])} cannot name the prepared file "
                            f"(letters, digits, '_', '-', '.' and spaces, not starting with '.' or a space); "
                            f"rename the file <Source>_<split>.json or fix info.name")
        return info["name"], info["split"]
    raise MocaError(f"{path}: cannot tell its source and split; name it <Source>_<split>.json "
                    f"(split one of {', '.join(SPLITS)}) or set info.name and info.split")


def parse_json(path: Path) -> dict:
    raw = read_bytes(path, "annotation file")
    try:
        with no_gc():
            data = loads_json(raw)
    except JSONError as exc:
        raise MocaError(f"{path}: not valid JSON ({exc.msg}{exc.where}); "
                        f"the file is truncated or not an Omni3D annotation file") from None
    if not isinstance(data, dict):
        raise MocaError(f"{path}: not an Omni3D annotation file "
                        "(top level must be an object with 'images' and 'annotations')")
    return data


def _records(path, items: list, kind: str) -> None:
    if not set(map(type, items)) <= {dict}:
        i = next(i for i, it in enumerate(items) if type(it) is not dict)
        raise MocaError(f"{where(path, f'{kind} #{i}')} must be an object, got {short(items[i])}")


def _images(path, images: list) -> Images:
    kind = "image"
    _records(path, images, kind)
    image_id = _ids(path, images, kind, "id")
    _check_unique(path, image_id, images, kind)
    size_bad = np.zeros(len(images), dtype=bool)
    sizes = []
    for field in ("width", "height"):
        value, bad = _integers(_column(images, field, None))
        bad |= value <= 0
        value[bad] = 1
        size_bad |= bad
        sizes.append(value)
    K, _ = _vectors(path, images, kind, "K", 3, 3, structural=True)
    file_path = _column(images, "file_path", None)
    path_bad = np.zeros(len(images), dtype=bool)
    if not all(type(p) is str and p for p in file_path):
        path_bad = np.array([not (type(p) is str and p) for p in file_path], dtype=bool)
        file_path = [p if ok else "" for p, ok in zip(file_path, ~path_bad, strict=True)]
    return Images(image_id, sizes[0], sizes[1], K, file_path,
                  faults={"bad_image_size": size_bad, "bad_file_path": path_bad})


def _tight_boxes(anns: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """bbox2D_tight -> (N, 4), the has-box mask and the fault mask.

    Absent, null, [] or holding a negative number ([-1, -1, -1, -1]) is 'no box'; a value of another
    type or length, or with an item that is not a finite number, is a fault of that annotation.
    """
    arr, bad = _vectors(None, anns, "annotation", "bbox2D_tight", 4, None, structural=False)
    if bad.any():
        col = _column(anns, "bbox2D_tight", None)
        absent = np.array([v is None or (type(v) is list and not v) for v in col], dtype=bool)
        bad &= ~absent
        arr[absent] = -1.0
    has = ~bad & ~(arr < 0).any(axis=1)
    arr[bad] = -1.0
    return arr, has, bad


def _annotations(path, anns: list) -> Annotations:
    kind = "annotation"
    _records(path, anns, kind)
    ann_id = _ids(path, anns, kind, "id")
    _check_unique(path, ann_id, anns, kind)
    image_id = _ids(path, anns, kind, "image_id")
    faults = {}
    names = _column(anns, "category_name", "")
    if not all(type(n) is str for n in names):
        faults["bad_category_name"] = np.array([not (type(n) is str or n is None) for n in names], dtype=bool)
        names = [n if type(n) is str else "" for n in names]
    cols = {}
    for field, unavailable in (("valid3D", True), ("behind_camera", False)):
        cols[field], faults[f"bad_{field}"] = _flags(_column(anns, field, unavailable), unavailable)
    for field in ("lidar_pts", "segmentation_pts", "depth_error", "truncation", "visibility"):
        cols[field], faults[f"bad_{field}"] = _numbers(_column(anns, field, -1), -1.0)
    bbox3d, faults["bad_bbox3D_cam"] = _vectors(path, anns, kind, "bbox3D_cam", 8, 3, structural=True)
    for field in ("center_cam", "dimensions"):
        cols[field], faults[f"bad_{field}"] = _vectors(path, anns, kind, field, 3, None, structural=False)
        cols[field][faults[f"bad_{field}"]] = 1.0
    tight, has_tight, faults["bad_tight_box"] = _tight_boxes(anns)
    return Annotations(ann_id=ann_id, image_id=image_id, category_name=np.array(names, dtype=str),
                       bbox3d_cam=bbox3d, tight_px=tight, has_tight=has_tight, faults=faults, **cols)


def _index(images: list, anns: list) -> COCO:
    from pycocotools.coco import COCO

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
    return Omni3DFile(path, source, split, data, images, anns)


def dumps(data: dict) -> bytes:
    """The annotation JSON as written by prepare (compact; numpy scalars/arrays allowed)."""
    with no_gc():
        return orjson.dumps(data, option=orjson.OPT_SERIALIZE_NUMPY)
