"""A `predict` run's output folder: the names of what it holds, what an interrupted run left done
(`--resume`), and the overlay video written frame by frame.

Lines are appended one image at a time and flushed, so a killed run leaves whole lines of whole
images plus at most one torn tail; `--resume` drops that tail (and any image with fewer lines than
its boxes) and skips the images already there.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import cv2
import numpy as np

from ...artifacts import write_atomic
from ...bounded import loads_json
from ...errors import MocaError
from .settings import PredictConfig

JSONL_FILE = "predictions.jsonl"
OVERLAY_DIR = "overlays"
VIDEO_OVERLAY_FILE = "overlay.mp4"
# A file name's limit on Linux/macOS file systems (ext4, XFS, APFS): a 255-byte picture name + `.png` is over.
NAME_MAX_BYTES = 255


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


def check_out(out: Path, cfg: PredictConfig, videos: bool, resume: bool, overwrite: bool) -> None:
    """`out` is new, or --overwrite replaces it, or --resume continues a predict output."""
    if resume and cfg.overlays and videos:
        raise MocaError("--resume with --overlays on a video: the overlay video cannot be continued; "
                        "rerun without --resume (or without --overlays)")
    if out.exists() and any(out.iterdir()) and not (resume or overwrite):
        raise MocaError(f"{out}: already exists; pass --resume to continue it, --overwrite to replace it, "
                        f"or choose another --out")
    if resume and out.exists() and any(out.iterdir()) and not (out / JSONL_FILE).is_file():
        raise MocaError(f"{out}: holds no {JSONL_FILE}; not a predict output to resume")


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


def overlay_written(out: Path, names: dict[Path, str]):
    """--resume --overlays: a picture is done only when its overlay is on disk too (a run that failed writing
    it, or was killed between its line and its overlay, predicts it again)."""
    def keep(key) -> bool:
        name = names.get(Path(key[0]))
        return key[1] is not None or (name is not None and (out / OVERLAY_DIR / overlay_file(name)).is_file())
    return keep


def _video_fps(path: Path) -> float:
    cap = cv2.VideoCapture(str(path))
    fps = cap.get(cv2.CAP_PROP_FPS) if cap.isOpened() else 0.0
    cap.release()
    return fps if fps and np.isfinite(fps) and fps > 0 else 25.0


class VideoSink:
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
