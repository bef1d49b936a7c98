"""The pictures of a `predict` run in input order: image files (named, or in a named folder) and video
frames, each with its boxes, decoded and letterboxed ahead on reading threads. A picture that cannot
be read comes through with its reason, so the run reports it by name and goes on."""

from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from ...data.images import Photo, read_photo
from ...errors import MocaError
from .settings import PredictConfig, is_video, read_limits

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".jp2", ".pgm", ".ppm", ".pnm")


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


def list_inputs(inputs: list[Path]) -> list[tuple[Path, str]]:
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


def iter_items(entries, source, cfg: PredictConfig, done: set, video_sink, letterboxed) -> Iterator[Item]:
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
