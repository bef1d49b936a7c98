"""`moca3d predict` over many images, folders or videos, with any 2D detector's boxes -> one predictions.jsonl.

Boxes come from a COCO results file (`--detections`: what YOLO, DETR, Grounding DINO or Detectron2
export), from a box file per picture (`--boxes DIR`), or from `--box`/`--boxes FILE` applied to every
picture (sources.py). Each line of `predictions.jsonl` is one box: the image (and video frame), the
detection's index in the file, its score and category, and the prediction (`BoxResult.to_dict`). A
picture that cannot be read is reported by name and skipped; the run goes on and counts it.

The folder is written in place and is complete when `manifest.json` appears (last); what a killed
run leaves and how `--resume` continues it: folder.py.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from ...artifacts import MANIFEST, write_manifest
from ...artifacts.writers import json_line, open_append
from ...config.predict import PredictConfig
from ...console import log, progress_bar
from ...data.detections import Detection
from ...draw import draw_results
from ...errors import MocaError
from ...results import box_results
from .folder import (
    JSONL_FILE,
    OVERLAY_DIR,
    VideoSink,
    check_out,
    overlay_file,
    overlay_names,
    overlay_written,
    read_done,
)
from .output import detection_fields, overlay_labels, round_floats, write_png
from .pictures import Item, iter_items, list_inputs
from .settings import is_video, load_predictor, model_refs
from .sources import box_source, cap_detections, check_matches

# Two more decimals than predictions.json (1e-5 px, 1e-6 m): a batched run can be checked against single calls.
JSONL_EXTRA_DIGITS = 2
JSON_DIGITS = 3               # predictions.json: pixels to 3 decimals, metres to 4, rotations to 6


def _lines(item: Item, results: list, kept: list[Detection], prepared) -> str:
    base = {"image": item.name, "frame": item.frame, "width": prepared.photo.width, "height": prepared.photo.height,
            "K": round_floats(prepared.K, 6), "K_assumed": prepared.K_assumed, "boxes_in_image": len(kept)}
    rows = [{**base, **detection_fields(d, item.rel), **r.to_dict(JSON_DIGITS + JSONL_EXTRA_DIGITS)}
            for r, d in zip(results, kept, strict=True)]
    return "".join(json_line(r, allow_nan=False) for r in rows)


def run_predict_many(cfg: PredictConfig, inputs: list[Path], out: Path, *, checkpoint, backbone,
                     boxes: list[list[float]] | None = None, boxes_dir: Path | None = None,
                     detections: Path | None = None, K: np.ndarray | None = None, resume: bool = False,
                     overwrite: bool = False, nhead: int | None = None) -> dict:
    """Predict every box of every picture into `out`/predictions.jsonl; returns the run's stats."""
    out = Path(out)
    dets, source = box_source(cfg, boxes, boxes_dir, detections)
    entries = list_inputs(inputs)
    videos = [p for p, _ in entries if is_video(p)]
    if dets is not None and not videos:
        check_matches(dets, detections, entries)
    check_out(out, cfg, bool(videos), resume, overwrite)
    predictor = load_predictor(cfg, checkpoint, backbone, nhead)

    if overwrite and not resume and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / MANIFEST).unlink(missing_ok=True)       # incomplete until this run finishes
    names = overlay_names(inputs, entries)
    done = read_done(out / JSONL_FILE, overlay_written(out, names) if cfg.overlays else (lambda key: True)) \
        if resume else set()
    sink = VideoSink(out, len(videos) == 1, names) if cfg.overlays and videos else None
    run = _Batches(cfg, predictor, out, sink, K, len(done), names)
    total = None if videos else len(entries)
    with open_append(out / JSONL_FILE) as f, progress_bar(total, "predict", "images") as bar:
        try:
            for item in iter_items(entries, source, cfg, done, sink, predictor.letterbox_photo):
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
    write_manifest(out, "predict", params, model_refs(predictor, detections), stats)
    _report(stats, cfg, out, bool(videos))
    return stats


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
