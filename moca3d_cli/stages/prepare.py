"""`moca3d prepare`: Omni3D JSONs -> prepared/ (annotations in MoCA3D format, samples.h5, report).

Per file, everything after parsing is vectorised over its annotations: projection of
`bbox3D_cam` with K, quality groups, the canonical corner order, the filters, letterbox targets
and virtual depth. Only box completion (per image, SAM2) and the JSON write touch records one by one.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..artifacts import input_ref, out_lock, publish
from ..artifacts.writers import write_atomic, write_json
from ..boxfill.boxes import BoxTable, fill_file, image_rows, projected_boxes, read_boxes_artifact
from ..config.data import QUALITIES, PrepareConfig
from ..console import PlainTable, log, print_table
from ..data.filters import (
    KEPT,
    REASONS,
    apply_post_box_rules,
    apply_pre_box_rules,
    assign,
    bad_intrinsics,
    clip_to_image,
    quality_index,
)
from ..data.omni3d import FILE_NAME, SPLITS, Omni3DFile, dumps, find_json_files, no_gc, read_omni3d
from ..data.paths import image_file_faults
from ..data.reference_counts import reference_kept
from ..data.samples import SAMPLES_FILE, Samples, write_samples
from ..errors import MocaError
from ..geometry import canonical_order, depth_to_virtual, letterbox_arrays, project
from ..recipe_loader import to_dict

BOX_SOURCES = ("annotated", "projected", "sam2")


@dataclass
class FileResult:
    """One input file after projection, ordering and filtering; arrays hold the kept rows only."""

    file: Omni3DFile
    kept: np.ndarray            # (M,) indices into the file's annotations
    reason: np.ndarray          # (N,) index into REASONS, KEPT for kept rows
    quality: np.ndarray         # (N,) index into QUALITIES
    uv_px: np.ndarray           # (M, 8, 2) canonical order, original pixels
    depth_m: np.ndarray         # (M, 8) canonical order
    order: np.ndarray           # (M, 8) Omni3D vertex index of each canonical corner
    box_px: np.ndarray          # (M, 4) tight box (annotated or completed)
    box_source: np.ndarray      # (M,) str
    image_row: np.ndarray       # (M,) row in the file's image table

    def counts(self) -> dict:
        n_reason = np.bincount(self.reason[self.reason != KEPT], minlength=len(REASONS))
        return {
            "file": str(self.file.path), "source": self.file.source, "split": self.file.split,
            "annotations": int(len(self.reason)), "kept": int(len(self.kept)),
            "dropped": {name: int(c) for name, c in zip(REASONS, n_reason, strict=True) if c},
            "quality": {q: int(c) for q, c in zip(QUALITIES, np.bincount(self.quality, minlength=3), strict=True)},
            "box_source": {s: int((self.box_source == s).sum()) for s in BOX_SOURCES},
            "reference_kept": reference_kept(self.file.source, self.file.split),
        }


@dataclass
class PrepareResult:
    out: Path
    manifest: dict
    report: dict
    timings_s: dict             # wall seconds of parse, process (vectorised + box completion), write
    cpu_s: dict                 # the same phases in CPU seconds of this process


class _Clock:
    def __init__(self):
        self.wall, self.cpu = {}, {}
        self._t, self._c = time.perf_counter(), time.process_time()

    def lap(self, name: str) -> None:
        t, c = time.perf_counter(), time.process_time()
        self.wall[name], self.cpu[name] = t - self._t, c - self._c
        self._t, self._c = t, c


def _sam2_boxes(file: Omni3DFile, candidates: np.ndarray, filler, table: BoxTable | None,
                images_root: Path | None) -> tuple[np.ndarray, np.ndarray]:
    """SAM2 boxes for `candidates` (annotation indices): from a boxes artifact, or computed here for them only."""
    if table is None:
        wanted = np.zeros(len(file.annotations), dtype=bool)
        wanted[candidates] = True
        table = fill_file(file, images_root, filler, wanted)
    ann_id = file.annotations.ann_id[candidates]
    boxes, ok, found = table.lookup(ann_id)
    if not found.all():
        raise MocaError(f"{file.path}: annotation {ann_id[~found][0]} has no bbox2D_tight and no row in the boxes "
                        f"artifact; rerun moca3d boxfill on these annotation files")
    return boxes, ok


def _complete_boxes(cfg: PrepareConfig, file: Omni3DFile, reason: np.ndarray, uv: np.ndarray, size: tuple,
                    filler, boxes: BoxTable | None, images_root: Path | None) -> tuple[np.ndarray, np.ndarray]:
    """(tight box in pixels, its source) per annotation: its own, else the one `cfg.box_fill` completes it with
    among those still kept; one it cannot complete is marked in `reason` and has source ""."""
    ann = file.annotations
    W, H = size
    box_px = ann.tight_px.copy()
    source = np.where(ann.has_tight, "annotated", "").astype("<U9")
    candidates = np.flatnonzero(~ann.has_tight & (reason == KEPT))
    if cfg.box_fill == "none":
        assign(reason, "no_tight_box", ~ann.has_tight)
        return box_px, source
    if cfg.box_fill == "projected":
        filled, ok = projected_boxes(uv[candidates], W[candidates].astype(np.float64),
                                     H[candidates].astype(np.float64), 0.0, 0.0)
    else:
        filled, ok = _sam2_boxes(file, candidates, filler, boxes, images_root)
    box_px[candidates[ok]] = filled[ok]
    source[candidates[ok]] = cfg.box_fill
    assign(reason, "box_fill_failed", source == "")
    return box_px, source


def process_file(file: Omni3DFile, cfg: PrepareConfig, filler=None, images_root: Path | None = None, *,
                 boxes: BoxTable | None = None) -> FileResult:
    """Project, order, complete boxes and filter one file's annotations (all vectorised but SAM2).

    With `box_fill: sam2` the boxes come from `boxes` (a `moca3d boxfill` table) or else from `filler`.
    """
    ann = file.annotations
    n = len(ann)
    image_row, found = image_rows(file)
    # Rows without an image read an extra identity camera of 1x1 px; the first rule drops them.
    lookup = np.where(found, image_row, len(file.images.image_id))
    K = np.concatenate([file.images.K, np.eye(3)[None]])[lookup]
    W = np.append(file.images.width, 1)[lookup]
    H = np.append(file.images.height, 1)[lookup]
    z = ann.bbox3d_cam[..., 2]
    corner_z_bad = (z <= 0).any(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = project(ann.bbox3d_cam, K)
    quality = quality_index(uv, W, H)
    order = canonical_order(uv)

    reason = np.full(n, KEPT, dtype=np.int16)
    image_faults = {**file.images.faults, **({} if images_root is None else image_file_faults(
        images_root, file.images.file_path, cfg.confine_symlinks))}
    masks = {"missing_image": ~found, "bad_intrinsics": bad_intrinsics(K), "corner_z_le_0": corner_z_bad,
             **{name: np.append(bad, False)[lookup] for name, bad in image_faults.items()}, **ann.faults}
    apply_pre_box_rules(cfg, reason, masks, ann.category_name, quality)

    box_px, source = _complete_boxes(cfg, file, reason, uv, (W, H), filler, boxes, images_root)
    box_px = clip_to_image(reason, box_px, W, H)
    apply_post_box_rules(cfg, reason, ann, box_px, W, H)

    kept = np.flatnonzero(reason == KEPT)
    order_k = order[kept]
    return FileResult(
        file=file, kept=kept, reason=reason, quality=quality,
        uv_px=np.take_along_axis(uv[kept], order_k[..., None], axis=1),
        depth_m=np.take_along_axis(z[kept], order_k, axis=1),
        order=order_k, box_px=box_px[kept], box_source=source[kept], image_row=image_row[kept],
    )


def annotation_records(result: FileResult) -> list[dict]:
    """The kept annotations in the reference's MoCA3D format, plus corner_order and bbox2D_tight_source."""
    anns = result.file.data["annotations"]
    q_names = np.asarray(QUALITIES)[result.quality[result.kept]].tolist()
    out = []
    for i, uvs, depth, q, order, src, box in zip(result.kept.tolist(), result.uv_px.tolist(),
                                                 result.depth_m.tolist(), q_names, result.order.tolist(),
                                                 result.box_source.tolist(), result.box_px.tolist(), strict=True):
        a = dict(anns[i])
        a["projected_corners"] = [{"u": u, "v": v} for u, v in uvs]
        a["depth"] = depth
        a["quality"] = q
        a["corner_order"] = order
        a["bbox2D_tight_source"] = src
        if src != "annotated":
            a["bbox2D_tight"] = box
        out.append(a)
    return out


def build_samples(results: list[FileResult], images_root: Path, letterbox_px: int,
                  confine_symlinks: bool = False) -> Samples:
    """Concatenate the kept rows of all files; the image table is the unique file paths, sorted."""
    paths = np.concatenate([np.asarray(r.file.images.file_path, dtype=object)[r.image_row]
                            for r in results]).astype(str)
    table, image_index = np.unique(paths, return_inverse=True)
    first = np.zeros(len(table), dtype=np.int64)
    first[image_index[::-1]] = np.arange(len(paths))[::-1]     # first row showing each image

    def cat(fn, dtype=None):
        parts = [fn(r) for r in results]
        return np.concatenate(parts).astype(dtype) if dtype else np.concatenate(parts)

    width = cat(lambda r: r.file.images.width[r.image_row], np.int64)
    height = cat(lambda r: r.file.images.height[r.image_row], np.int64)
    image_id = cat(lambda r: r.file.images.image_id[r.image_row], np.int64)
    for name, arr in (("width", width), ("height", height)):
        clash = arr != arr[first][image_index]
        if clash.any():
            i = int(np.flatnonzero(clash)[0])
            raise MocaError(f"image '{paths[i]}': two input files give it different {name}s; fix the JSONs")
    K = cat(lambda r: r.file.images.K[r.image_row])
    uv = cat(lambda r: r.uv_px)
    box = cat(lambda r: r.box_px)
    depth_m = cat(lambda r: r.depth_m)
    scale, new_w, new_h, pad_left, pad_top = letterbox_arrays(width, height, letterbox_px)
    offset = np.stack([pad_left, pad_top], axis=-1).astype(np.float64)
    corners_norm = (uv * scale[:, None, None] + offset[:, None, :]) / letterbox_px
    box_norm = (box.reshape(-1, 2, 2) * scale[:, None, None] + offset[:, None, :]).reshape(-1, 4) / letterbox_px
    lb = np.stack([scale, pad_left, pad_top, np.zeros_like(scale)], axis=-1)
    return Samples(
        ann_id=cat(lambda r: r.file.annotations.ann_id[r.kept], np.int64),
        image_index=image_index.astype(np.int64),
        dataset=cat(lambda r: np.full(len(r.kept), r.file.source, dtype=object)).astype(str),
        split=cat(lambda r: np.full(len(r.kept), r.file.split, dtype=object)).astype(str),
        corners_norm=corners_norm.astype(np.float32),
        box_norm=box_norm.astype(np.float32),
        depth_virtual=depth_to_virtual(depth_m, height, K[:, 1, 1]).astype(np.float32),
        depth_m=depth_m.astype(np.float32),
        K=K.astype(np.float32),
        bbox3d_cam=cat(lambda r: r.file.annotations.bbox3d_cam[r.kept]).astype(np.float32),
        corner_order=cat(lambda r: r.order, np.int8),
        letterbox=lb.astype(np.float32),
        box_px=box.astype(np.float32),
        box_source=cat(lambda r: r.box_source).astype(str),
        category=cat(lambda r: r.file.annotations.category_name[r.kept]).astype(str),
        file_path=table,
        width=width[first], height=height[first], image_id=image_id[first],
        images_root=str(images_root), letterbox_px=int(letterbox_px), confine_symlinks=bool(confine_symlinks),
    )


def read_inputs(paths, splits) -> list[Omni3DFile]:
    """Parse and validate every input file of the chosen splits; any structural fault stops here."""
    files = []
    for path in find_json_files(paths):
        m = FILE_NAME.match(path.name)
        if m and m["split"] not in splits:
            continue
        f = read_omni3d(path)
        if f.split in splits:
            files.append(f)
    if not files:
        raise MocaError(f"{', '.join(map(str, paths))}: no annotation file of the splits {', '.join(splits)}")
    names: dict = {}
    for f in files:
        if f.name in names:
            raise MocaError(f"{f.path}: gives {f.name} like {names[f.name]}; pass each <Source>_<split> once")
        names[f.name] = f.path
    ids = np.concatenate([f.annotations.ann_id for f in files])
    owner = np.concatenate([np.full(len(f.annotations), i) for i, f in enumerate(files)])
    order = np.argsort(ids, kind="stable")
    dup = np.flatnonzero(ids[order][1:] == ids[order][:-1])
    if dup.size:
        a, b = order[dup[0]], order[dup[0] + 1]
        raise MocaError(f"{files[owner[b]].path}: annotation {ids[b]} field 'id' is also used in "
                        f"{files[owner[a]].path}; annotation ids must be unique across files")
    return files


def _vs_reference(row: dict) -> str:
    ref = row.get("reference_kept")
    return "-" if ref is None else f"{ref:,} ({100.0 * row['kept'] / ref:.0f} %)"


def _report_table(report: dict):
    table = PlainTable(title="moca3d prepare: annotations kept (next to the reference's), and dropped by the first "
                             "rule they fail")
    for col, justify in (("source", "left"), ("split", "left"), ("in", "right"), ("kept", "right"),
                         ("reference (ours/ref)", "right"), ("dropped by reason", "left")):
        table.add_column(col, justify=justify, overflow="fold")
    for row in report["files"] + [report["total"]]:
        reasons = ", ".join(f"{r} {n}" for r, n in row["dropped"].items()) or "-"
        table.add_row(row["source"], row["split"], str(row["annotations"]), str(row["kept"]), _vs_reference(row),
                      reasons)
    return table


def _total(counts: list[dict]) -> dict:
    total = {"source": "total", "split": "", "annotations": 0, "kept": 0, "dropped": {},
             "quality": dict.fromkeys(QUALITIES, 0), "box_source": dict.fromkeys(BOX_SOURCES, 0)}
    for c in counts:
        total["annotations"] += c["annotations"]
        total["kept"] += c["kept"]
        for key in ("dropped", "quality", "box_source"):
            for k, v in c[key].items():
                total[key][k] = total[key].get(k, 0) + v
    total["dropped"] = {r: total["dropped"][r] for r in REASONS if total["dropped"].get(r)}
    # A total to compare only when every file has a reference count (else it would compare unlike sets).
    refs = [c["reference_kept"] for c in counts]
    total["reference_kept"] = sum(refs) if refs and None not in refs else None
    return total


def _check_kept(counts: list[dict], images_root: Path) -> None:
    """An artifact without a sample is of no use downstream: one line with what dropped everything."""
    total = _total(counts)
    if total["kept"]:
        return
    top = sorted(total["dropped"].items(), key=lambda kv: -kv[1])[:3]
    hint = (f"; are the images under --images-root {images_root}?"
            if any(r in ("image_not_found", "image_outside_root") for r, _ in top) else "")
    raise MocaError(f"{', '.join(c['file'] for c in counts)}: no annotation kept of {total['annotations']} "
                    f"(dropped: {', '.join(f'{r} {n}' for r, n in top) or 'none'}){hint}")


def _check_options(cfg: PrepareConfig, images_root: Path, out: Path, boxes: Path | None, overwrite: bool,
                   source: str) -> Path:
    """One line for each setting that cannot work, before anything is read; returns the resolved images root."""
    cfg.check(source)
    unknown = [s for s in cfg.splits if s not in SPLITS]
    if unknown or not cfg.splits:
        raise MocaError(f"{source}: 'prepare.splits' must list some of {', '.join(SPLITS)}, got {cfg.splits}")
    images_root = Path(images_root)
    if not images_root.is_dir():
        raise MocaError(f"{images_root}: --images-root is not a folder (the folder file_path is relative to)")
    if boxes is not None and cfg.box_fill != "sam2":
        raise MocaError(f"--boxes {boxes}: SAM2 boxes, but prepare.box_fill is '{cfg.box_fill}'; "
                        "drop one of them or set --box-fill sam2")
    if cfg.box_fill == "sam2" and boxes is None and not (cfg.sam2_checkpoint and Path(cfg.sam2_checkpoint).exists()):
        raise MocaError(f"--box-fill sam2 needs --boxes DIR (from moca3d boxfill) or --sam2 CKPT (an original "
                        f"sam2.1_hiera_*.pt or a Hugging Face SAM2 folder; the recipe's {cfg.sam2_checkpoint} is not "
                        f"here), or --box-fill none")
    if out.exists() and not overwrite and any(out.iterdir()):
        raise MocaError(f"{out}: already exists; choose another --out or pass --overwrite")
    return images_root.resolve()


def _box_source(cfg: PrepareConfig, files: list[Omni3DFile], boxes: Path | None) -> tuple[object, object, list]:
    """(SAM2 filler, boxes table, extra input refs) for `box_fill: sam2`; nothing otherwise."""
    if cfg.box_fill != "sam2":
        return None, None, []
    if boxes is not None:
        table, ref = read_boxes_artifact(boxes, files)
        return None, table, [ref]
    from ..boxfill.boxes import Sam2BoxFiller

    ref = input_ref("sam2", Path(cfg.sam2_checkpoint))
    return Sam2BoxFiller(cfg.sam2_checkpoint, device=cfg.device), None, [ref]


def _write(pub, results: list[FileResult], samples: Samples, report: dict) -> None:
    (pub.path / "annotations").mkdir()
    for r in results:
        data = dict(r.file.data)
        data["annotations"] = annotation_records(r)
        write_atomic(pub.path / "annotations" / f"{r.file.name}.json", dumps(data))
    write_samples(pub.path / SAMPLES_FILE, samples)
    write_json(pub.path / "report.json", report, indent=2)
    pub.stats = {"samples": len(samples), "images": samples.num_images,
                 "annotations": report["total"]["annotations"], "dropped": report["total"]["dropped"]}


# Keys that shape the data only with SAM2 box completion: under any other box_fill they did nothing.
SAM2_ONLY = ("sam2_checkpoint", "device")


def identity_params(params: dict) -> dict:
    """The params the prepared id is of: those that shaped the data (a SAM2 checkpoint path or a device
    under box_fill none or projected did not, and would otherwise make identical data look different).
    With SAM2 the checkpoint is an input by its sha256, so its path is left out there too."""
    drop = SAM2_ONLY if params.get("box_fill") != "sam2" else ("sam2_checkpoint",)
    return {k: v for k, v in params.items() if k not in drop}


def run_prepare(cfg: PrepareConfig, omni3d: list, images_root: Path, out: Path, *, letterbox_px: int,
                boxes: Path | None = None, overwrite: bool = False, source: str = "config") -> PrepareResult:
    """Build the prepared artifact at `out` from Omni3D annotation files/folders `omni3d`, its targets in
    a letterbox of `letterbox_px` (the recipe's model.input_size, which every later stage checks against).

    `boxes`: a `moca3d boxfill` artifact made for the same annotation files, used for `box_fill: sam2`
    instead of running SAM2 here.
    """
    out = Path(out)
    with out_lock(out):  # from the start: a second prepare on this --out stops before reading anything
        return _prepare(cfg, omni3d, images_root, out, letterbox_px, boxes, overwrite, source)


def _prepare(cfg: PrepareConfig, omni3d: list, images_root: Path, out: Path, letterbox_px: int, boxes: Path | None,
             overwrite: bool, source: str) -> PrepareResult:
    images_root = _check_options(cfg, images_root, out, boxes, overwrite, source)
    clock = _Clock()
    with no_gc():  # the parsed JSON is millions of objects; each collection would rescan them all
        files = read_inputs(omni3d, cfg.splits)
        inputs = [input_ref(f.name, f.path) for f in files]
        clock.lap("parse")

        filler, table, box_inputs = _box_source(cfg, files, boxes)
        results = [process_file(f, cfg, filler, images_root, boxes=table) for f in files]
        counts = [r.counts() for r in results]
        _check_kept(counts, images_root)
        samples = build_samples(results, images_root, letterbox_px, cfg.confine_symlinks)
        report = {"reasons": list(REASONS), "files": counts, "total": _total(counts),
                  "images": samples.num_images, "samples": len(samples)}
        clock.lap("process")

        params = {**to_dict(cfg), "letterbox_px": letterbox_px, "images_root": str(images_root)}
        with publish(out, "prepared", params, inputs + box_inputs, overwrite=overwrite,
                     identity=identity_params(params)) as pub:
            _write(pub, results, samples, report)
        # Free the parsed JSON while collection is still off: re-enabled with millions of objects
        # alive, the first collection would walk them all just before they are freed.
        files = results = None
        clock.lap("write")

    print_table(_report_table(report))
    log(f"prepared {len(samples)} samples on {samples.num_images} images -> {out}")
    return PrepareResult(out, pub.manifest, report, clock.wall, clock.cpu)
