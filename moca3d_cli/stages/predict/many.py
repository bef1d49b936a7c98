"""`moca3d predict` over many images, folders or videos, with any 2D detector's boxes -> one predictions.jsonl.

Boxes come from a COCO results file (`--detections`: what YOLO, DETR, Grounding DINO or Detectron2
export), from a box file per picture (`--boxes DIR`), or from `--box`/`--boxes FILE` applied to every
picture. Each line of `predictions.jsonl` is one
box: the image (and video frame), the detection's index in the file, its score and category, and
the prediction (`BoxResult.to_dict`). A picture that cannot be read is reported by name and
skipped; the run goes on and counts it.

The folder is written in place and is complete when `manifest.json` appears (last). Lines are
appended one image at a time and flushed, so a killed run leaves whole lines of whole images plus
at most one torn tail; `--resume` drops that tail (and any image with fewer lines than its boxes)
and skips the images already there.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from ...artifacts import MANIFEST, input_ref, sha256_file, write_atomic, write_manifest
from ...bounded import loads_json, read_json, short
from ...console import log, progress_bar
from ...data.images import Photo, read_photo
from ...draw import draw_results
from ...errors import MocaError
from ...model.backbone import checkpoint_file
from ...results import box_results
from .output import detection_fields, overlay_labels, round_floats, write_png
from .settings import PredictConfig, is_video, load_predictor, read_boxes_file, read_limits

JSONL_FILE = "predictions.jsonl"
OVERLAY_DIR = "overlays"
VIDEO_OVERLAY_FILE = "overlay.mp4"
# Two more decimals than predictions.json (1e-5 px, 1e-6 m): a batched run can be checked against single calls.
JSONL_EXTRA_DIGITS = 2
JSON_DIGITS = 3               # predictions.json: pixels to 3 decimals, metres to 4, rotations to 6
# A file name's limit on Linux/macOS file systems (ext4, XFS, APFS): a 255-byte picture name + `.png` is over.
NAME_MAX_BYTES = 255
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".jp2", ".pgm", ".ppm", ".pnm")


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


def read_detections(path: Path, min_score: float = 0.0, categories: list | None = None) -> Detections:
    """COCO results: a list, or {"images": [...], "annotations" | "detections": [...]}; a MocaError names the record."""
    path = Path(path)
    data = read_json(path, "--detections file")
    images = {}
    if isinstance(data, dict):
        listed = data.get("images") or []
        if not isinstance(listed, list):
            raise MocaError(f"{path}: field 'images': expected a list of {{id, file_name}}, got {short(listed)}")
        for i, im in enumerate(listed):
            name = im.get("file_name", im.get("file_path")) if isinstance(im, dict) else None
            if not isinstance(name, str) or not isinstance(im.get("id"), (int, str)):
                raise MocaError(f"{path}: images[{i}]: needs 'id' (a number or name) and 'file_name'")
            images[im["id"]] = name.removeprefix("./")
        data = data.get("annotations", data.get("detections"))
    if not isinstance(data, list):
        raise MocaError(f"{path}: expected COCO results, a list of {{image_id | file_name, bbox, score, "
                        f"category_id}} (or an object with 'images' and 'annotations')")
    wanted = {str(c) for c in categories or []}
    out = Detections()
    for i, d in enumerate(data):
        where = f"{path}: detection {i}"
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


@dataclass
class Item:
    """One picture to predict: an image file or a video frame, with its boxes."""

    name: str                     # what the JSONL calls it: the path as given (a frame: the video's)
    rel: str                      # its name relative to the input folder (overlay name, detection match)
    frame: int | None
    detections: list
    photo: Photo | None = None
    boxed: np.ndarray | None = None   # the network's letterbox of `photo`, made on a reading thread
    error: str = ""               # unreadable: the reason, naming the file
    skipped: str = ""             # "done" (in the output already) or "no boxes"


def _list_inputs(inputs: list[Path]) -> list[tuple[Path, str]]:
    """(path, name relative to its input) of every image and video named or inside a named folder."""
    found = []
    for p in inputs:
        if p.is_dir():
            files = sorted(q for q in p.rglob("*") if q.is_file() and q.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise MocaError(f"{p}: no images in this folder ({', '.join(IMAGE_SUFFIXES[:4])}, ...)")
            found += [(q, q.relative_to(p).as_posix()) for q in files]
        else:
            found.append((p, p.name))   # a missing file is reported by name and skipped, like any bad image
    return found


def overlay_names(inputs: list[Path], entries: list[tuple[Path, str]]) -> dict[Path, str]:
    """Each picture's overlay name: its path from the inputs' common folder, suffix kept, so that
    `a.jpg` and `a.png`, or `d1/x.jpg` and `d2/x.jpg`, never share one (the same inputs give the same
    names, so --resume continues them)."""
    roots = [p.absolute() if p.is_dir() else p.absolute().parent for p in inputs]
    base = Path(os.path.commonpath(roots))
    return {path: path.absolute().relative_to(base).as_posix() for path, _ in entries}


def fit_name(rel: str, suffix: str) -> str:
    """`rel + suffix`, its last component shortened to fit NAME_MAX_BYTES when it does not: the name's start
    and a hash of the whole, so that two long names sharing a start still get two files (and --resume the same)."""
    head, _, last = rel.rpartition("/")
    raw = os.fsencode(last)
    if len(raw) + len(os.fsencode(suffix)) <= NAME_MAX_BYTES:
        return rel + suffix
    digest = hashlib.sha256(raw).hexdigest()[:16]
    keep = NAME_MAX_BYTES - len(os.fsencode(suffix)) - len(digest) - 1
    short_name = raw[:keep].decode("utf-8", "ignore")      # a character cut in two is dropped, not mangled
    return (head + "/" if head else "") + f"{short_name}-{digest}{suffix}"


def overlay_file(rel: str) -> str:
    return fit_name(rel, ".png")


def cap_detections(found: list[Detection], cap: int, name: str) -> list[Detection]:
    """At most `cap` of a picture's detections, the highest-scoring, with a line saying so (10^6 boxes for one
    image ran for minutes at gigabytes); boxes without scores (typed or from a box file) over the cap are an
    error, as dropping some of them would be a guess."""
    if len(found) <= cap:
        return found
    if any(d.score is None for d in found):
        raise MocaError(f"{name}: {len(found)} boxes, over predict.max_boxes_per_image={cap}; split them or raise "
                        f"the cap (predict.max_boxes_per_image=N)")
    log(f"predict: {name}: {len(found)} detections, over predict.max_boxes_per_image={cap}: the {cap} "
        f"highest-scoring are predicted (raise the cap to keep more)")
    return sorted(found, key=lambda d: -d.score)[:cap]


def _frames(path: Path) -> Iterator[tuple[int, np.ndarray]]:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise MocaError(f"{path}: cannot open the video (missing, or a codec OpenCV lacks)")
    try:
        index = 0
        while True:
            ok, bgr = cap.read()
            if not ok:
                return
            cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=bgr)
            yield index, bgr
            index += 1
    finally:
        cap.release()


def _video_fps(path: Path) -> float:
    cap = cv2.VideoCapture(str(path))
    fps = cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0
    cap.release()
    return fps if fps and np.isfinite(fps) and fps > 0 else 25.0


def read_done(path: Path, keep=lambda key: True) -> set:
    """(image, frame) keys complete in a JSONL of an interrupted run and passing `keep` (e.g. its overlay was
    written); the file is cut back to those images' lines, so the others are predicted again."""
    if not path.is_file():
        return set()
    raw = path.read_bytes()
    whole = raw[:raw.rfind(b"\n") + 1]
    records, counts = [], {}
    for line in whole.splitlines():
        try:
            rec = loads_json(line)                    # JSONError (a ValueError): never a RecursionError
            key, n = (rec["image"], rec.get("frame")), int(rec["boxes_in_image"])
        except (ValueError, KeyError, TypeError):
            raise MocaError(f"{path}: a line is not a predict record; not resumable (use another --out)") from None
        records.append((key, n, line))
        counts[key] = counts.get(key, 0) + 1
    done = {key for key, n, _ in records if counts[key] == n and keep(key)}
    if len(whole) != len(raw) or len(done) != len(counts):
        write_atomic(path, b"".join(line + b"\n" for key, _, line in records if key in done))
    return done


class BoxFiles:
    """--boxes DIR: a box file per picture, `DIR/<name relative to its input, suffix .json>` (a video's for all
    its frames), in the --boxes format; a picture without one has no boxes."""

    def __init__(self, directory: Path):
        self.directory, self._cache = Path(directory), {}

    def lookup(self, rel: str, path: Path, frame: int | None) -> list[Detection]:
        if rel not in self._cache:

            file = self.directory / Path(rel).with_suffix(".json")
            boxes = read_boxes_file(file)[0] if file.is_file() else []
            self._cache = {rel: [Detection(i, tuple(b), None, None) for i, b in enumerate(boxes)]}
        return self._cache[rel]


class FixedBoxes:
    """--box/--boxes FILE: the same boxes for every picture."""

    def __init__(self, boxes):
        self.boxes = [Detection(i, tuple(b), None, None) for i, b in enumerate(boxes)]

    def lookup(self, rel: str, path: Path, frame: int | None) -> list[Detection]:
        return self.boxes


def _video_items(path: Path, rel: str, source, done: set, video_sink) -> Iterator[Item]:
    if video_sink is not None:
        video_sink.open(path)
    try:
        for frame, rgb in _frames(path):
            found = source.lookup(rel, path, frame)
            if (str(path), frame) not in done:
                yield Item(str(path), rel, frame, found, Photo(rgb, rgb.shape[1], rgb.shape[0]))
    except MocaError as exc:
        yield Item(str(path), rel, None, [], error=str(exc))


def _read(path: Path, cfg: PredictConfig, letterboxed) -> tuple[Photo, np.ndarray]:
    """The decoded picture and its network letterbox (`letterboxed`: Predictor.letterbox_photo)."""
    photo = read_photo(path, not cfg.ignore_exif, cfg.max_side_px, read_limits(cfg))
    return photo, letterboxed(photo)


def _start(path: Path, rel: str, source, cfg: PredictConfig, done: set, pool, letterboxed):
    """A finished Item (skipped, or its boxes unreadable), or (its boxes, the future of its decoded picture
    and letterbox)."""
    try:
        found = source.lookup(rel, path, None)
    except MocaError as exc:
        return Item(str(path), rel, None, [], error=str(exc))
    if (str(path), None) in done or not found:
        return Item(str(path), rel, None, [], skipped="done" if found else "no boxes")
    return found, pool.submit(_read, path, cfg, letterboxed)


def _items(entries, source, cfg: PredictConfig, done: set, video_sink, letterboxed) -> Iterator[Item]:
    """Every picture in input order; pictures with no boxes still pass (videos draw every frame).

    Pictures are decoded and letterboxed ahead, at most a batch ahead, on `decode_workers` threads
    (OpenCV releases the GIL), so the next batch's reading overlaps the network's pass: on a GPU, or
    on a second CPU core.
    """
    ahead = cfg.batch_size + cfg.decode_workers
    with ThreadPoolExecutor(max(1, cfg.decode_workers)) as pool:
        window: deque = deque()
        pos = 0
        while window or pos < len(entries):
            # Queue the pictures that follow, up to the next video (its frames are read in turn).
            while pos < len(entries) and len(window) < ahead and not (window and window[-1][2] is None):
                path, rel = entries[pos]
                pos += 1
                window.append((path, rel, None if is_video(path) else _start(path, rel, source, cfg, done, pool,
                                                                                 letterboxed)))
            path, rel, started = window.popleft()
            if started is None:
                yield from _video_items(path, rel, source, done, video_sink)
            elif isinstance(started, Item):
                yield started
            else:
                found, future = started
                try:
                    (photo, boxed), error = future.result(), ""
                except MocaError as exc:
                    photo, boxed, error = None, None, str(exc)
                yield Item(str(path), rel, None, found, photo, boxed, error)


class _VideoSink:
    """overlay.mp4 (one video) or overlays/<name>.mp4: every frame, annotated where it had boxes."""

    def __init__(self, out: Path, single: bool, names: dict[Path, str]):
        self.out, self.single, self.names, self.writer, self.path = out, single, names, None, None

    def open(self, video: Path) -> None:
        self.close()
        self.path = video
        name = self.names[video]
        self.target = (self.out / VIDEO_OVERLAY_FILE if self.single else
                       self.out / OVERLAY_DIR / (fit_name(name[:-4], name[-4:]) if name.lower().endswith(".mp4")
                                                 else fit_name(name, ".mp4")))
        self.target.parent.mkdir(parents=True, exist_ok=True)

    def write(self, rgb: np.ndarray) -> None:
        if self.writer is None:
            h, w = rgb.shape[:2]
            self.writer = cv2.VideoWriter(str(self.target), cv2.VideoWriter_fourcc(*"mp4v"), _video_fps(self.path),
                                          (w, h))
            if not self.writer.isOpened():
                raise MocaError(f"{self.target}: OpenCV cannot write an mp4v video here")
        self.writer.write(np.ascontiguousarray(rgb[..., ::-1]))

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()
            self.writer = None


def _lines(item: Item, results: list, kept: list[Detection], prepared) -> str:
    base = {"image": item.name, "frame": item.frame, "width": prepared.photo.width, "height": prepared.photo.height,
            "K": round_floats(prepared.K, 6), "K_assumed": prepared.K_assumed, "boxes_in_image": len(kept)}
    rows = [{**base, **detection_fields(d, item.rel), **r.to_dict(JSON_DIGITS + JSONL_EXTRA_DIGITS)}
            for r, d in zip(results, kept, strict=True)]
    return "".join(json.dumps(r, allow_nan=False, separators=(",", ":")) + "\n" for r in rows)


def run_predict_many(cfg: PredictConfig, inputs: list[Path], out: Path, *, checkpoint, backbone,
                     boxes: list[list[float]] | None = None, boxes_dir: Path | None = None,
                     detections: Path | None = None, K: np.ndarray | None = None, resume: bool = False,
                     overwrite: bool = False, nhead: int | None = None) -> dict:
    """Predict every box of every picture into `out`/predictions.jsonl; returns the run's stats."""
    out = Path(out)
    dets, source = _box_source(cfg, boxes, boxes_dir, detections)
    entries = _list_inputs(inputs)
    videos = [p for p, _ in entries if is_video(p)]
    if dets is not None and not videos:
        _check_matches(dets, detections, entries)
    _check_out(out, cfg, bool(videos), resume, overwrite)
    predictor = load_predictor(cfg, checkpoint, backbone, nhead)

    if overwrite and not resume and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / MANIFEST).unlink(missing_ok=True)       # incomplete until this run finishes
    names = overlay_names(inputs, entries)
    done = read_done(out / JSONL_FILE, _overlay_written(out, names) if cfg.overlays else (lambda key: True)) \
        if resume else set()
    sink = _VideoSink(out, len(videos) == 1, names) if cfg.overlays and videos else None
    run = _Batches(cfg, predictor, out, sink, K, len(done), names)
    total = None if videos else len(entries)
    with open(out / JSONL_FILE, "a") as f, progress_bar(total, "predict", "images") as bar:
        try:
            for item in _items(entries, source, cfg, done, sink, predictor.letterbox_photo):
                bar.advance(1, worked=int(run.add(item, f)))
            run.flush(f)
        finally:
            if sink is not None:
                sink.close()
    stats = run.stats
    _check_results(stats, run.bad, dets, predictor, out)
    params = {"inputs": [str(p) for p in inputs], "detections": None if detections is None else str(detections),
              "boxes_dir": None if boxes_dir is None else str(boxes_dir),
              "boxes_px": None if not boxes else round_floats(boxes, 3), "K": None if K is None else round_floats(K, 6),
              "min_score": cfg.min_score, "categories": list(cfg.categories), "overlays": cfg.overlays,
              "dtype": cfg.dtype, "exif": not cfg.ignore_exif}
    refs = [input_ref("checkpoint", predictor.checkpoint),
            input_ref("backbone", checkpoint_file(predictor.backbone.checkpoint))]
    if detections is not None:
        refs.append({"role": "detections", "path": str(Path(detections).resolve()),
                     "id": "sha256:" + sha256_file(Path(detections))})
    write_manifest(out, "predict", params, refs, stats)
    _report(stats, cfg, out, bool(videos))
    return stats


def _overlay_written(out: Path, names: dict[Path, str]):
    """--resume --overlays: a picture is done only when its overlay is on disk too (a run that failed writing
    it, or was killed between its line and its overlay, predicts it again)."""
    def keep(key) -> bool:
        name = names.get(Path(key[0]))
        return key[1] is not None or (name is not None and (out / OVERLAY_DIR / overlay_file(name)).is_file())
    return keep


def _box_source(cfg: PredictConfig, boxes, boxes_dir: Path | None, detections: Path | None):
    """Exactly one source of boxes: (the detections or None, the source the pictures' boxes come from)."""
    given = [name for name, v in (("--detections", detections), ("--box/--boxes FILE", boxes),
                                  ("--boxes DIR", boxes_dir)) if v is not None]
    if len(given) != 1:
        raise MocaError("predict: give one source of boxes for the pictures: --detections COCO_RESULTS.json, "
                        "--boxes DIR (a box file per picture), or --box/--boxes FILE (the same boxes for every "
                        "picture)" + (f"; got {' and '.join(given)}" if given else ""))
    if cfg.decode_workers < 0:
        raise MocaError(f"predict.decode_workers={cfg.decode_workers}: must be 0 or more (threads decoding ahead)")
    if boxes and len(boxes) > cfg.max_boxes_per_image:
        cap_detections([Detection(i, tuple(b), None, None) for i, b in enumerate(boxes)], cfg.max_boxes_per_image,
                       "--box/--boxes FILE")
    dets = read_detections(detections, cfg.min_score, cfg.categories) if detections is not None else None
    return dets, dets if dets is not None else BoxFiles(boxes_dir) if boxes_dir is not None else FixedBoxes(boxes)


def _check_matches(dets: Detections, path: Path, entries: list[tuple[Path, str]]) -> None:
    """Detections of which not one names an input picture are an error (a run would predict nothing)."""
    for p, rel in entries:
        dets.lookup(rel, p, None)
    if not dets.used:
        raise MocaError(unmatched_error(path, dets, [rel for _, rel in entries]))


def _check_out(out: Path, cfg: PredictConfig, videos: bool, resume: bool, overwrite: bool) -> None:
    """`out` is new, or --overwrite replaces it, or --resume continues a predict output."""
    if resume and cfg.overlays and videos:
        raise MocaError("--resume with --overlays on a video: the overlay video cannot be continued; "
                        "rerun without --resume (or without --overlays)")
    if out.exists() and any(out.iterdir()) and not (resume or overwrite):
        raise MocaError(f"{out}: already exists; pass --resume to continue it, --overwrite to replace it, "
                        f"or choose another --out")
    if resume and out.exists() and any(out.iterdir()) and not (out / JSONL_FILE).is_file():
        raise MocaError(f"{out}: holds no {JSONL_FILE}; not a predict output to resume")


class _Batches:
    """Pictures in input order, gathered into backbone batches and written (lines, overlays) batch by batch."""

    def __init__(self, cfg: PredictConfig, predictor, out: Path, sink, K: np.ndarray | None, skipped_done: int,
                 names: dict[Path, str]):
        self.cfg, self.predictor, self.out, self.sink, self.K, self.names = cfg, predictor, out, sink, K, names
        self.stats = {"images": 0, "frames": 0, "boxes": 0, "invalid_boxes": 0, "skipped_done": skipped_done,
                      "bad_images": 0, "without_boxes": 0, "clipped": 0, "dropped_outside": 0,
                      "small_boxes": 0, "over_cap_dropped": 0}
        self.bad: list[str] = []
        self.pending: list = []   # (item, prepared or None, kept detections) in input order, flushed in batches

    def _skip(self, name: str, error: str) -> None:
        self.stats["bad_images"] += 1
        self.bad.append(name)
        log(f"predict: skipped {error}")

    def add(self, item: Item, f) -> bool:
        """One picture (or frame): counted, prepared for the network and queued; a full batch is flushed.
        -> whether it goes through the network (else it was skipped: done, unreadable, no boxes)."""
        stats = self.stats
        if item.error or item.skipped:
            if item.error:
                self._skip(item.name, item.error)
            elif item.skipped == "no boxes":
                stats["without_boxes"] += 1
            return False
        prepared, kept = None, []
        if item.photo is not None and item.detections:
            try:
                capped = cap_detections(item.detections, self.cfg.max_boxes_per_image, item.name)
            except MocaError as exc:          # a box file of its own for this picture, over the cap
                self._skip(item.name, str(exc))
                return False
            stats["over_cap_dropped"] += len(item.detections) - len(capped)
            try:      # the input contract (inputs.py): past the edge clipped, wholly outside dropped
                prepared = self.predictor.prepare(item.photo, [d.box_px for d in capped], self.K,
                                                  name=item.name, warn=False, boxed=item.boxed)
            except MocaError as exc:      # e.g. a --K that is no camera for this picture's size
                item.error = str(exc)
                self._skip(item.name, f"{item.name}: {exc}")
                return False
            kept = [capped[i] for i in prepared.boxes.index]
            stats["clipped"] += int(prepared.boxes.clipped.sum())
            stats["dropped_outside"] += prepared.boxes.dropped_outside
            stats["small_boxes"] += int(prepared.small.sum())
            prepared = prepared if kept else None
        if prepared is None and item.photo is not None:
            stats["without_boxes"] += 1
        stats["frames" if item.frame is not None else "images"] += prepared is not None
        self.pending.append((item, prepared, kept))
        # A batch for the backbone, or frames without boxes piling up (videos keep their order).
        batch = self.predictor.batch_size
        if sum(p is not None for _, p, _ in self.pending) >= batch or len(self.pending) >= 4 * batch:
            self.flush(f)
        return prepared is not None

    def flush(self, f) -> None:
        """Run the network on the queued pictures and write their lines and overlays, durably."""
        nets = [(i, p) for i, (_, p, _) in enumerate(self.pending) if p is not None]
        results = dict(zip((i for i, _ in nets), self.predictor.run([p for _, p in nets]), strict=True))
        for i, (item, prepared, kept) in enumerate(self.pending):
            boxes = None
            if prepared is not None:
                dec = results[i][0]
                boxes = box_results(prepared.boxes, dec, prepared.K, prepared.K_assumed)
            # the overlay before the lines: one that cannot be written leaves no line --resume would count done
            if self.cfg.overlays and item.photo is not None:
                self._overlay(item, boxes, kept)
            if prepared is not None:
                f.write(_lines(item, boxes, kept, prepared))
                self.stats["boxes"] += len(kept)
                self.stats["invalid_boxes"] += int((~dec["valid"]).sum())
        f.flush()
        os.fsync(f.fileno())
        self.pending.clear()

    def _overlay(self, item: Item, boxes: list | None, kept: list[Detection]) -> None:
        image = (draw_results(item.photo.rgb, boxes, overlay_labels(kept), item.photo.scale, self.cfg.free_corners)
                 if boxes is not None else item.photo.rgb)
        if item.frame is not None:
            self.sink.write(image)
        elif boxes is not None:
            target = self.out / OVERLAY_DIR / overlay_file(self.names[Path(item.name)])
            target.parent.mkdir(parents=True, exist_ok=True)
            write_png(target, image)


def _check_results(stats: dict, bad: list[str], dets, predictor, out: Path) -> None:
    """Detections that matched no picture counted; a run that predicted nothing usable is an error."""
    if dets is not None:
        stats["detections_unmatched"] = dets.unused()
        stats["detections_filtered"] = dets.dropped
        if stats["detections_unmatched"]:
            log(f"predict: {dets.total() - stats['detections_unmatched']} of {dets.total()} detection(s) matched "
                f"the inputs; {stats['detections_unmatched']} name pictures not among them (the first: "
                f"{dets.first_unused()})")
    if bad:
        log(f"predict: {len(bad)} picture(s) could not be read and were skipped: {', '.join(bad[:5])}"
            + (" ..." if len(bad) > 5 else ""))
    if bad and not stats["images"] + stats["frames"]:
        raise MocaError(f"predict: not one picture could be predicted ({len(bad)} skipped; the first: {bad[0]}); "
                        f"{out} is left incomplete")
    if stats["boxes"] and stats["invalid_boxes"] == stats["boxes"]:
        raise MocaError(f"{predictor.checkpoint}: the model returned non-finite corners or depths for every box "
                        f"(a broken checkpoint?); {out} is left incomplete")


def _report(stats: dict, cfg: PredictConfig, out: Path, videos: bool) -> None:
    log(f"predict: {stats['boxes']} box(es) in {stats['images']} image(s)"
        + (f" and {stats['frames']} frame(s)" if videos else "")
        + f" -> {out / JSONL_FILE}; {stats['bad_images']} unreadable, {stats['without_boxes']} without boxes, "
          f"{stats['skipped_done']} already done"
        + (f", {stats['invalid_boxes']} box(es) with non-finite outputs (valid: false)" if stats["invalid_boxes"]
           else "")
        + (f", {stats['small_boxes']} box(es) under the {cfg.min_box_area_px:g} px² (512 frame) training saw"
           if stats["small_boxes"] else ""))
