"""A 2D detector's boxes as COCO results (what YOLO, DETR, Grounding DINO or Detectron2 export): read,
filtered by score and category, and matched to the pictures they name.

A list of `{image_id | file_name, bbox, score, category_id}` (`bbox` x, y, w, h in pixels), or an object
with that list under `annotations` (or `detections`) and an `images` list of `{id, file_name}` naming a
detector's image ids that are not file stems. A fault names the file, the record and the field.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..bounded import read_json, short
from ..errors import MocaError


@dataclass(frozen=True)
class Detection:
    index: int                    # position in the detections file (or in --box/--boxes)
    box_px: tuple                 # x1, y1, x2, y2
    score: float | None
    category_id: int | str | None
    image_id: int | str | None = None     # as the detector gave it
    file_name: str | None = None          # the detector's (its own, or its images table's for the image_id)


@dataclass
class Detections:
    """A COCO results file, filtered: detections by file name and by image id."""

    by_file: dict = field(default_factory=dict)
    by_id: dict = field(default_factory=dict)
    dropped: int = 0              # below --min-score or outside --categories
    filtered: set = field(default_factory=set)    # the ("file" | "id", key) of those dropped: a match all the same
    used: set = field(default_factory=set)
    _base: dict | None = None     # file names by their last component, for `lookup`'s suffix match

    def _add(self, table: dict, key, det: Detection) -> None:
        table.setdefault(key, []).append(det)

    def lookup(self, rel: str, path: Path, frame: int | None) -> list[Detection]:
        """The detections of an image (its name relative to its input, its path, its stem as id, or a
        file_name that ends its path, e.g. `SynKITTI/images/x.jpg` for one picture named alone) or a frame."""
        keys = ([("id", frame)] if frame is not None else
                [("file", rel), ("file", path.as_posix()), ("file", path.name), ("id", path.stem)]
                + ([("id", int(path.stem))] if path.stem.isdigit() else []))
        if frame is None:
            whole = path.absolute().as_posix()
            keys += [("file", k) for k in self._by_base().get(path.name, ()) if whole.endswith("/" + k)]
        for kind, key in keys:
            table = self.by_file if kind == "file" else self.by_id
            if key in table or (kind, key) in self.filtered:
                self.used.add((kind, key))
                return table.get(key, [])
        return []

    def _by_base(self) -> dict:
        if self._base is None:
            self._base = {}
            for key in self.by_file:
                self._base.setdefault(Path(key).name, []).append(key)
        return self._base

    def unused(self) -> int:
        return sum(len(v) for k, v in self.by_file.items() if ("file", k) not in self.used) + sum(
            len(v) for k, v in self.by_id.items() if ("id", k) not in self.used)

    def total(self) -> int:
        return sum(map(len, self.by_file.values())) + sum(map(len, self.by_id.values()))

    def first_unused(self) -> str:
        """The first detection (in file order) that names no input, as its image_id or file_name."""
        first = min(((v[0].index, kind, k) for kind, table in (("file", self.by_file), ("id", self.by_id))
                     for k, v in table.items() if (kind, k) not in self.used), default=None)
        if first is None:           # every detection filtered out: one of those
            first = (0, *next(iter(self.filtered), ("id", None)))
        return f"file_name {first[2]!r}" if first[1] == "file" else f"image_id {first[2]!r}"


def unmatched_error(path: Path, dets: Detections, names: list[str]) -> str:
    """The line for detections of which not one names an input: the first name, what the inputs are called."""
    shown = ", ".join(repr(n) for n in names[:2]) + (", ..." if len(names) > 2 else "")
    stem = Path(names[0]).stem if names else "000001"
    return (f"{path}: not one of its {dets.total()} detection(s) names an input (the first: {dets.first_unused()}); "
            f"the inputs are {shown}, matched by file_name (that path, relative to the folder given, or one ending "
            f"it) or by image_id = the file's stem (e.g. {stem!r}); a detector's image_ids that are not file stems "
            f"need a COCO 'images' list of {{id, file_name}} in the same file, the detections under 'annotations'")


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and np.isfinite(value)


def _images_table(path: Path, listed) -> dict:
    """A COCO `images` list -> {id: file_name}."""
    if not isinstance(listed, list):
        raise MocaError(f"{path}: field 'images': expected a list of {{id, file_name}}, got {short(listed)}")
    images = {}
    for i, im in enumerate(listed):
        name = im.get("file_name", im.get("file_path")) if isinstance(im, dict) else None
        if not isinstance(name, str) or not isinstance(im.get("id"), (int, str)):
            raise MocaError(f"{path}: images[{i}]: needs 'id' (a number or name) and 'file_name'")
        images[im["id"]] = name.removeprefix("./")
    return images


def _checked(where: str, d) -> tuple[list, float | None]:
    """A record's bbox and score, checked."""
    if not isinstance(d, dict):
        raise MocaError(f"{where}: expected an object, got {short(d)}")
    bbox = d.get("bbox")
    if not isinstance(bbox, list) or len(bbox) != 4 or not all(_number(v) for v in bbox):
        raise MocaError(f"{where} field 'bbox': expected 4 finite numbers x, y, w, h, got {short(bbox)}")
    if bbox[2] <= 0 or bbox[3] <= 0:
        raise MocaError(f"{where} field 'bbox': width and height must be positive, got {bbox}")
    score = d.get("score")
    if score is not None and not _number(score):
        raise MocaError(f"{where} field 'score': expected a number, got {short(score, 40)}")
    return bbox, score


def read_detections(path: Path, min_score: float = 0.0, categories: list | None = None) -> Detections:
    """COCO results: a list, or {"images": [...], "annotations" | "detections": [...]}; a MocaError names the record."""
    path = Path(path)
    data = read_json(path, "--detections file")
    images = {}
    if isinstance(data, dict):
        images = _images_table(path, data.get("images") or [])
        data = data.get("annotations", data.get("detections"))
    if not isinstance(data, list):
        raise MocaError(f"{path}: expected COCO results, a list of {{image_id | file_name, bbox, score, "
                        f"category_id}} (or an object with 'images' and 'annotations')")
    wanted = {str(c) for c in categories or []}
    out = Detections()
    for i, d in enumerate(data):
        where = f"{path}: detection {i}"
        bbox, score = _checked(where, d)
        category = d.get("category_id")
        image_id = d.get("image_id") if isinstance(d.get("image_id"), (int, str)) else None
        file_name = d["file_name"] if isinstance(d.get("file_name"), str) else images.get(image_id)
        if (score is not None and score < min_score) or (wanted and str(category) not in wanted):
            out.dropped += 1
            out.filtered.add(("file", file_name.removeprefix("./")) if file_name is not None else ("id", image_id))
            continue
        x, y, w, h = (float(v) for v in bbox)
        det = Detection(i, (x, y, x + w, y + h), None if score is None else float(score), category,
                        None if isinstance(image_id, bool) else image_id, file_name)
        if isinstance(d.get("file_name"), str):
            out._add(out.by_file, d["file_name"].removeprefix("./"), det)
        elif not isinstance(image_id, (int, str)) or isinstance(image_id, bool):
            raise MocaError(f"{where}: needs 'image_id' (a number or name) or 'file_name'")
        elif image_id in images:
            out._add(out.by_file, images[image_id], det)
        else:
            out._add(out.by_id, image_id, det)
    return out
