"""`moca3d predict`: images + 2D boxes (+ K) -> corners, depths and a 3D box per box, with pictures.

A thin layer over `moca3d_cli.Predictor` (predictor.py holds the network side, model/postprocess.py the
decoding of corners and depths and the cuboid, results.py the JSON of a box). One image with boxes typed
or in a box file writes `predictions.json` + `overlay.png` (+ heatmaps.png, control/), built in a
temporary sibling and renamed into place with its manifest. Many images, folders or videos with a
detector's COCO results go through `stages/predict/many.py` (one `predictions.jsonl`, resumable).
Pictures are read as displayed (EXIF orientation applied, data/images.py `read_photo`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ... import draw
from ...artifacts import input_ref, out_lock, publish, sha256_file
from ...artifacts.writers import write_json
from ...config.predict import PredictConfig
from ...console import log
from ...data.detections import Detection, read_detections, unmatched_error
from ...data.images import read_photo
from ...errors import MocaError
from ...geometry import letterbox_image
from ...inputs import image_boxes
from ...results import box_results
from .many import JSON_DIGITS, run_predict_many
from .output import box_counts, detection_fields, overlay_labels, round_floats, write_control, write_png
from .settings import (
    is_video,
    load_predictor,
    model_refs,
    parse_K,
    parse_numbers,
    read_boxes_file,
    read_limits,
    train_run,
)
from .sources import cap_detections

PREDICTIONS_FILE = "predictions.json"
OVERLAY_FILE = "overlay.png"
HEATMAPS_FILE = "heatmaps.png"
CONTROL_DIR = "control"


def run_predict_command(sections: dict, inputs: list[Path], out: Path, *, checkpoint, backbone, box: list[str],
                        boxes: Path | None, detections: Path | None, K: str | None, resume: bool,
                        overwrite: bool) -> dict:
    """`moca3d predict`: the boxes typed (`--box X1,Y1,X2,Y2`) and from a box file or folder, the intrinsics
    `FX,FY,CX,CY`, the recipe's predict section (warning below the training filter's smallest box unless it
    names its own) and the command line's model.nhead, then `run_predict`."""
    cfg = sections["predict"]
    if cfg.min_box_area_px is None:  # the training filter's smallest box is the one definition of "too small"
        cfg = dataclasses.replace(cfg, min_box_area_px=sections["prepare.min_area_px"])
    given = [parse_numbers(b, 4, "--box") for b in box]
    ids = list(range(len(given)))
    boxes_dir = boxes if boxes is not None and boxes.is_dir() else None
    if boxes is not None and boxes_dir is None:
        more, more_ids = read_boxes_file(boxes)
        given += more
        ids += more_ids
    named = bool(box) or (boxes is not None and boxes_dir is None)     # a box file may hold no boxes
    return run_predict(cfg, inputs, out, checkpoint=checkpoint, backbone=backbone, boxes=given if named else None,
                       ids=ids,
                       boxes_dir=boxes_dir, detections=detections, K=parse_K(K), resume=resume, overwrite=overwrite,
                       nhead=sections["model.nhead"])


def run_predict(cfg: PredictConfig, inputs: list[Path], out: Path, *, checkpoint, backbone,
                boxes: list[list[float]] | None = None, ids: list | None = None, boxes_dir: Path | None = None,
                detections: Path | None = None, K: np.ndarray | None = None, resume: bool = False,
                overwrite: bool = False, nhead: int | None = None) -> dict:
    """Predict into `out`. One image (boxes typed, in a box file or in --detections): predictions.json +
    overlay.png (returned); folders, several images, videos: predictions.jsonl (stats).
    `nhead`: the head count of a checkpoint that records no config."""
    inputs = [Path(p) for p in inputs]
    if not inputs:
        raise MocaError("predict: name an image, a folder of images or a video")
    single = (len(inputs) == 1 and not inputs[0].is_dir() and not is_video(inputs[0]) and boxes_dir is None
              and not resume)
    if not single:
        if cfg.heatmaps or cfg.control:
            raise MocaError("--heatmaps/--control: for one image only, not with folders, videos or several images")
        with out_lock(out):  # the JSONL grows in place, so two runs on one --out must not interleave
            return run_predict_many(cfg, inputs, out, checkpoint=checkpoint, backbone=backbone, boxes=boxes,
                                    boxes_dir=boxes_dir, detections=detections, K=K, resume=resume,
                                    overwrite=overwrite, nhead=nhead)
    return run_predict_image(cfg, inputs[0], boxes, out, checkpoint=checkpoint, backbone=backbone, ids=ids,
                             K=K, overwrite=overwrite, detections=detections, nhead=nhead)


def _image_boxes(cfg: PredictConfig, image: Path, photo, boxes, ids, detections: Path | None):
    """(boxes (N, 4) as given, their Detections, the box ids) of the one image: typed or from a box file, or
    its detections in a COCO results file. Checked here by the input contract (inputs.py), before the
    model loads; `Predictor.prepare` clips them."""
    if detections is None:
        if boxes is None:
            raise MocaError("no box given: pass --box X1,Y1,X2,Y2 (repeatable), --boxes FILE.json or "
                            "--detections COCO_RESULTS.json")
        cap_detections([Detection(i, tuple(b), None, None) for i, b in enumerate(boxes)], cfg.max_boxes_per_image,
                       str(image))
        ids = list(ids or []) or list(range(len(boxes)))
        dets = [Detection(i, tuple(b), None, None) for i, b in enumerate(boxes)]
    else:
        if boxes:
            raise MocaError("predict: give one source of boxes: --detections or --box/--boxes, not both")
        found = read_detections(detections, cfg.min_score, cfg.categories)
        dets = cap_detections(found.lookup(image.name, image, None), cfg.max_boxes_per_image, str(image))
        if not found.used:
            raise MocaError(unmatched_error(detections, found, [image.name]))
        ids = [d.index for d in dets]
    box_arr = np.asarray([d.box_px for d in dets], dtype=np.float64).reshape(-1, 4)
    image_boxes(box_arr, photo.width, photo.height, f"boxes of {image}")
    return box_arr, dets, ids


def run_predict_image(cfg: PredictConfig, image: Path, boxes: list[list[float]] | None, out: Path, *, checkpoint,
                      backbone, ids: list | None = None, K: np.ndarray | None = None, overwrite: bool = False,
                      detections: Path | None = None, nhead: int | None = None) -> dict:
    """Predict the cuboid of every box of `image` into `out`; returns the predictions.json content."""
    image, out = Path(image), Path(out)
    photo = read_photo(image, not cfg.ignore_exif, cfg.max_side_px, read_limits(cfg))
    boxes_px, dets, ids = _image_boxes(cfg, image, photo, boxes, ids, detections)
    if out.exists() and not overwrite and any(out.iterdir()):
        raise MocaError(f"{out}: already exists; choose another --out or pass --overwrite")
    predictor = load_predictor(cfg, checkpoint, backbone, nhead)
    item = predictor.prepare(photo, boxes_px, K, name=str(image))
    [(dec, heatmaps)] = predictor.run([item], heatmaps=cfg.heatmaps)
    if not dec["valid"].all():
        raise MocaError(f"{predictor.checkpoint}: the model returned non-finite corners or depths for box(es) "
                        f"{np.flatnonzero(~dec['valid']).tolist()} (a broken checkpoint?)")
    results = box_results(item.boxes, dec, item.K, item.K_assumed)
    dets = [dets[r.index] for r in results]      # a box wholly outside the picture has no result
    ids = [ids[r.index] if r.index < len(ids) else r.index for r in results]
    result = _predictions_json(image, item, predictor, [
        {"index": r.index, "id": i, **detection_fields(d, image.name), **r.to_dict(JSON_DIGITS)}
        for r, d, i in zip(results, dets, ids, strict=True)])
    result["dropped_outside"] = results.dropped_outside
    params = {"boxes_px": round_floats(item.boxes_px, 3), "K": None if item.K_assumed else round_floats(item.K, 6),
              "detections": None if detections is None else str(detections),
              "heatmaps": cfg.heatmaps, "control": cfg.control, "dtype": cfg.dtype, "exif": not cfg.ignore_exif}
    inputs = [{"role": "image", "path": str(image.resolve()), "id": "sha256:" + sha256_file(image)},
              *model_refs(predictor, detections)]
    run = train_run(predictor.checkpoint)
    if run is not None:
        inputs.append(input_ref("train", run, "train"))
    with publish(out, "predict", params, inputs, overwrite=overwrite) as pub:
        write_json(pub.path / PREDICTIONS_FILE, result, allow_nan=False)
        write_png(pub.path / OVERLAY_FILE, draw.draw_results(photo.rgb, results, overlay_labels(dets), photo.scale,
                                                                    cfg.free_corners))
        _extras(cfg, pub.path, photo, item, predictor, dec, heatmaps, ids)
        pub.stats = {"boxes": len(results), "K_assumed": item.K_assumed, **box_counts(results)}
    log(f"predict: {len(results)} box(es) -> {out / PREDICTIONS_FILE}, {out / OVERLAY_FILE}"
        + (f", {out / HEATMAPS_FILE}" if cfg.heatmaps and len(results) else "")
        + (f", {out / CONTROL_DIR}/" if cfg.control else ""))
    return result


def _predictions_json(image: Path, item, predictor, objects: list[dict]) -> dict:
    W, H, lb, K_used, assumed = item.photo.width, item.photo.height, item.lb, item.K, item.K_assumed
    mc, net = predictor.model.config, predictor.backbone
    return {
        "image": str(image.resolve()), "width": W, "height": H,
        "camera": {"K": round_floats(K_used, 6), "assumed": assumed,
                   "note": ("given with --K" if not assumed else
                            "no --K: MoCA3D's virtual camera (f = 512 px at 512 px image height, so f = H = "
                            f"{K_used[1, 1]:g} px here; principal point at the image centre); metric depths and "
                            "3D corners hold for that camera only")},
        "letterbox": {"size": lb.size, "scale": lb.scale, "pad_left": lb.pad_left, "pad_top": lb.pad_top,
                      "new_w": lb.new_w, "new_h": lb.new_h},
        "model": {"checkpoint": str(predictor.checkpoint.resolve()), "head": mc.head, "backbone": net.name,
                  "backbone_sha256": net.checkpoint_sha256, "device": str(predictor.device)},
        "corner_order": "MoCA3D canonical 2D order: the 4 lowest corners in the image by u, then the 4 upper by u",
        "objects": objects,
    }


def _extras(cfg: PredictConfig, folder: Path, photo, item, predictor, dec: dict, heatmaps, ids: list) -> None:
    """heatmaps.png and control/, when asked for."""
    if cfg.heatmaps and heatmaps is not None:        # None: no box, so no heatmap
        boxes_lb = item.box_norm * predictor.input_size
        image_lb = letterbox_image(photo.rgb, photo.letterbox_of_pixels(item.lb))
        write_png(folder / HEATMAPS_FILE,
                  draw.heatmap_montage(image_lb, heatmaps, boxes_lb, dec["corners_letterbox_px"]))
    if cfg.control:
        write_control(folder / CONTROL_DIR, (photo.height, photo.width), item.boxes_px, ids, dec, item.K,
                      item.K_assumed, cfg.control_thickness_px)
