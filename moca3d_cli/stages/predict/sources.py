"""Where a picture's boxes come from: a COCO results file (`--detections`), a box file per picture
(`--boxes DIR`), or `--box`/`--boxes FILE` applied to every picture; and the cap on boxes per picture."""

from __future__ import annotations

from pathlib import Path

from ...console import log
from ...data.detections import Detection, Detections, read_detections, unmatched_error
from ...errors import MocaError
from .settings import PredictConfig, read_boxes_file


def cap_detections(found: list[Detection], cap: int, name: str) -> list[Detection]:
    """At most `cap` of a picture's detections, the highest-scoring, with a line saying so (a picture's
    time and memory grow with its boxes); boxes without scores (typed or from a box file) over the cap
    are an error, as dropping some of them would be a guess."""
    if len(found) <= cap:
        return found
    if any(d.score is None for d in found):
        raise MocaError(f"{name}: {len(found)} boxes, over predict.max_boxes_per_image={cap}; split them or raise "
                        f"the cap (predict.max_boxes_per_image=N)")
    log(f"predict: {name}: {len(found)} detections, over predict.max_boxes_per_image={cap}: the {cap} "
        f"highest-scoring are predicted (raise the cap to keep more)")
    return sorted(found, key=lambda d: -d.score)[:cap]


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


def box_source(cfg: PredictConfig, boxes, boxes_dir: Path | None, detections: Path | None):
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


def check_matches(dets: Detections, path: Path, entries: list[tuple[Path, str]]) -> None:
    """Detections of which not one names an input picture are an error (a run would predict nothing)."""
    for p, rel in entries:
        dets.lookup(rel, p, None)
    if not dets.used:
        raise MocaError(unmatched_error(path, dets, [rel for _, rel in entries]))
