"""SAM2 box completion: a tight 2D box for annotations without `bbox2D_tight`.

The prompt is the box of the projected 3D corners (amodal); SAM2 segments inside it and the mask's
extent becomes the box, as the reference's `fill_missing_bbox2d_sam2.py` does.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ..artifacts import atomic_path, cached_sha256
from ..errors import MocaError
from ..geometry import project


def mask_boxes(masks: np.ndarray, inclusive_end: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(N, H, W) bool -> boxes (N, 4) float64 x1,y1,x2,y2 and ok (N,) bool.

    x1/x2 are the min/max column index of the true pixels and y1/y2 the min/max row index:
    inclusive pixel indices as the reference writes them, so a mask one pixel wide has x2 == x1.
    This differs from Omni3D's continuous boxes, where that pixel spans [x1, x1 + 1];
    `inclusive_end=False` adds 1 to x2/y2 to give that form. A box is rejected (ok False, NaN row)
    when the mask is empty or its inclusive width or height is < 1 px, as in the reference.
    """
    masks = np.asarray(masks, dtype=bool)
    boxes = np.full((masks.shape[0], 4), np.nan)
    cols, rows = masks.any(axis=1), masks.any(axis=2)  # (N, W), (N, H)
    nonempty = cols.any(axis=1)
    width = masks.shape[2]
    height = masks.shape[1]
    x1 = cols.argmax(axis=1)
    x2 = width - 1 - cols[:, ::-1].argmax(axis=1)
    y1 = rows.argmax(axis=1)
    y2 = height - 1 - rows[:, ::-1].argmax(axis=1)
    ok = nonempty & (x2 - x1 >= 1) & (y2 - y1 >= 1)
    end = 0 if inclusive_end else 1
    boxes[ok] = np.stack([x1, y1, x2 + end, y2 + end], axis=1)[ok]
    return boxes, ok


class Sam2BoxFiller:
    """Tight boxes from SAM2 masks, one encoder pass per image and one decoder batch for its prompts.

    `checkpoint_path`: an original `sam2.1_hiera_*.pt` or a Hugging Face SAM2 folder;
    `config_path`: the config YAML of an original checkpoint whose architecture is none of the released
    sizes, when it is not `<stem>.yaml` beside it. `checkpoint_sha256` is recorded for provenance.
    """

    def __init__(self, checkpoint_path, device=None, config_path=None, dynamic_multimask: bool | None = None,
                 inclusive_end: bool = True):
        from .sam2 import load_sam2

        self.checkpoint_path = Path(checkpoint_path)
        self.predictor = load_sam2(self.checkpoint_path, device=device, config_path=config_path,
                                   dynamic_multimask=dynamic_multimask)
        weights = self.checkpoint_path / "model.safetensors" if self.checkpoint_path.is_dir() else self.checkpoint_path
        self.checkpoint_sha256 = cached_sha256(weights)
        self.inclusive_end = inclusive_end

    def boxes(self, image_rgb: np.ndarray, prompts_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """image (H, W, 3) uint8 RGB, prompts (N, 4) x1,y1,x2,y2 px -> boxes (N, 4) float64, ok (N,)."""
        boxes, ok, _ = self.boxes_and_scores(image_rgb, prompts_px)
        return boxes, ok

    def boxes_and_scores(self, image_rgb: np.ndarray, prompts_px: np.ndarray):
        """As `boxes`, plus SAM2's predicted mask IoU per prompt (N,) float32."""
        prompts_px = np.asarray(prompts_px, dtype=np.float64).reshape(-1, 4)
        if len(prompts_px) == 0:
            return np.zeros((0, 4)), np.zeros(0, dtype=bool), np.zeros(0, dtype=np.float32)
        result = self.predictor(image_rgb, prompts_px)
        boxes, ok = mask_boxes(result.masks.numpy(), self.inclusive_end)
        return boxes, ok, result.iou_predictions.numpy().astype(np.float32)


# ---------------------------------------------------------------------------------------------
# What to complete, and the completed boxes as a table (shared by `moca3d boxfill` and `prepare`)

PROMPT_RULE = ("box of the 8 projected bbox3D_cam corners clamped to [0, W-1] x [0, H-1] (the reference's); "
               "degenerate after clamping, or a corner at z <= 0: failed without a SAM2 call")


def image_rows(file) -> tuple[np.ndarray, np.ndarray]:
    """Each annotation's row in the file's image table (meaningless where missing), and whether its image exists."""
    ids = file.images.image_id
    wanted = file.annotations.image_id
    if not len(ids):
        return np.zeros(len(wanted), dtype=np.int64), np.zeros(len(wanted), dtype=bool)
    order = np.argsort(ids, kind="stable")
    rows = order[np.minimum(np.searchsorted(ids[order], wanted), len(ids) - 1)]
    return rows, ids[rows] == wanted


def projected_boxes(uv_px: np.ndarray, width: np.ndarray, height: np.ndarray, lo: float, hi_offset: float):
    """Box of the 8 projected corners clamped to [lo, W - hi_offset] x [lo, H - hi_offset]; ok where non-degenerate."""
    x1 = np.clip(uv_px[..., 0].min(axis=-1), lo, width - hi_offset)
    x2 = np.clip(uv_px[..., 0].max(axis=-1), lo, width - hi_offset)
    y1 = np.clip(uv_px[..., 1].min(axis=-1), lo, height - hi_offset)
    y2 = np.clip(uv_px[..., 1].max(axis=-1), lo, height - hi_offset)
    box = np.stack([x1, y1, x2, y2], axis=-1)
    return box, (x2 > x1) & (y2 > y1)


@dataclass
class ImageWork:
    """One image's annotations without a tight box, with their SAM2 prompts."""

    file_name: str              # <Source>_<split> of the annotation file
    file_path: str              # the image, relative to --images-root
    image_id: int
    width: int
    height: int
    ann_id: np.ndarray          # (n,) int64
    prompts_px: np.ndarray      # (n, 4) x1, y1, x2, y2
    valid: np.ndarray           # (n,) bool: a usable prompt (else the annotation fails without a SAM2 call)


def missing_box_work(file, wanted: np.ndarray | None = None) -> list[ImageWork]:
    """Per image of `file` (image-table order), every annotation whose bbox2D_tight is missing.

    `moca3d boxfill` takes them all, independent of the filter thresholds, so one boxfill serves any
    later `prepare` of the same files; `wanted` (N,) bool narrows them (prepare's one-step shortcut
    completes only the filters' survivors). Annotations whose image is not in the file are left out.
    """
    ann = file.annotations
    rows, found = image_rows(file)
    todo = np.flatnonzero(~ann.has_tight & found & (True if wanted is None else wanted))
    if not len(todo):
        return []
    rows_t = rows[todo]
    W = file.images.width[rows_t].astype(np.float64)
    H = file.images.height[rows_t].astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = project(ann.bbox3d_cam[todo], file.images.K[rows_t])
    prompts, valid = projected_boxes(uv, W, H, 0.0, 1.0)
    valid &= (ann.bbox3d_cam[todo, :, 2] > 0).all(axis=1) & np.isfinite(prompts).all(axis=1)
    by_image = np.argsort(rows_t, kind="stable")
    starts = np.flatnonzero(np.r_[True, rows_t[by_image][1:] != rows_t[by_image][:-1]])
    work = []
    for group in np.split(by_image, starts[1:]):
        r = int(rows_t[group[0]])
        work.append(ImageWork(file.name, str(file.images.file_path[r]), int(file.images.image_id[r]),
                              int(file.images.width[r]), int(file.images.height[r]), ann.ann_id[todo[group]],
                              prompts[group], valid[group]))
    return work


def fill_image(filler: "Sam2BoxFiller", images_root: Path, work: ImageWork,
               annotation_file: Path | str = "") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """SAM2 on one image for all its valid prompts (one encoder pass, batched decoder) -> boxes, ok, scores."""
    from ..data.images import load_image_rgb
    from ..data.paths import image_path

    n = len(work.ann_id)
    boxes, ok, scores = np.full((n, 4), -1.0), np.zeros(n, dtype=bool), np.full(n, np.nan, dtype=np.float32)
    if not work.valid.any():
        return boxes, ok, scores
    source = f"{annotation_file or work.file_name}: image id {work.image_id}"
    path = image_path(Path(images_root), work.file_path, source)
    image = load_image_rgb(path)
    if image.shape[:2] != (work.height, work.width):
        raise MocaError(f"{path}: image is {image.shape[1]}x{image.shape[0]} but {annotation_file or work.file_name} "
                        f"says {work.width}x{work.height}; boxes would not line up")
    b, o, s = filler.boxes_and_scores(image, work.prompts_px[work.valid])
    boxes[work.valid], ok[work.valid], scores[work.valid] = np.where(o[:, None], b, -1.0), o, s
    return boxes, ok, scores


@dataclass
class BoxTable:
    """Completed boxes, one row per annotation that had no tight box (the `boxes` artifact's content)."""

    file_name: np.ndarray       # (R,) str <Source>_<split>
    ann_id: np.ndarray          # (R,) int64
    image_id: np.ndarray        # (R,) int64
    file_path: np.ndarray       # (R,) str, relative to the images root
    box_px: np.ndarray          # (R, 4) float64 x1, y1, x2, y2 (-1 where failed)
    ok: np.ndarray              # (R,) bool
    score: np.ndarray           # (R,) float32 SAM2's predicted IoU (NaN where no SAM2 call)

    @classmethod
    def concat(cls, parts: list["BoxTable"]) -> "BoxTable":
        if not parts:
            return cls(np.zeros(0, dtype=str), *(np.zeros(0, dtype=np.int64),) * 2, np.zeros(0, dtype=str),
                       np.zeros((0, 4)), np.zeros(0, dtype=bool), np.zeros(0, dtype=np.float32))
        return cls(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)))

    @classmethod
    def from_image(cls, work: ImageWork, boxes, ok, scores) -> "BoxTable":
        n = len(work.ann_id)
        return cls(np.full(n, work.file_name), np.asarray(work.ann_id, dtype=np.int64),
                   np.full(n, work.image_id, dtype=np.int64), np.full(n, work.file_path),
                   np.asarray(boxes, dtype=np.float64).reshape(n, 4), np.asarray(ok, dtype=bool),
                   np.asarray(scores, dtype=np.float32))

    def __len__(self) -> int:
        return int(self.ann_id.shape[0])

    def lookup(self, ann_id: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows for `ann_id` -> boxes (n, 4), ok (n,), found (n,) (annotation ids are unique across files)."""
        order = np.argsort(self.ann_id, kind="stable")
        if not len(order):
            return np.full((len(ann_id), 4), -1.0), np.zeros(len(ann_id), bool), np.zeros(len(ann_id), bool)
        pos = order[np.minimum(np.searchsorted(self.ann_id[order], ann_id), len(order) - 1)]
        found = self.ann_id[pos] == ann_id
        return self.box_px[pos], self.ok[pos] & found, found


def fill_file(file, images_root: Path, filler: "Sam2BoxFiller", wanted: np.ndarray | None = None) -> BoxTable:
    """One file's missing boxes in this process (`prepare --box-fill sam2`; `moca3d boxfill` shards the same work)."""
    from ..console import progress_bar

    work = missing_box_work(file, wanted)
    parts = []
    with progress_bar(len(work), f"SAM2 boxes {file.name}", unit="images") as bar:
        for w in work:
            parts.append(BoxTable.from_image(w, *fill_image(filler, images_root, w, file.path)))
            bar.advance(1)
    return BoxTable.concat(parts)


BOXES_FILE = "boxes.h5"
_STR_COLUMNS = ("file_name", "file_path")


def write_box_table(path: Path, table: BoxTable, attrs: dict) -> None:
    """`boxes.h5`: one dataset per BoxTable column, written atomically (artifacts.atomic_path)."""
    import h5py

    with atomic_path(Path(path)) as tmp, h5py.File(tmp, "w") as f:
        for fld in fields(BoxTable):
            value = getattr(table, fld.name)
            if fld.name in _STR_COLUMNS:
                f.create_dataset(fld.name, data=np.asarray(value, dtype=object), dtype=h5py.string_dtype("utf-8"))
            else:
                f.create_dataset(fld.name, data=value)
        for k, v in attrs.items():
            f.attrs[k] = v


def read_box_table(path: Path) -> tuple[BoxTable, dict]:
    import h5py

    path = Path(path)
    if not path.is_file():
        raise MocaError(f"{path}: missing; the boxes artifact is incomplete (rerun moca3d boxfill)")
    try:
        with h5py.File(path, "r") as f:
            cols = {}
            for fld in fields(BoxTable):
                if fld.name not in f:
                    raise MocaError(f"{path}: dataset '{fld.name}' missing; not a moca3d boxes file")
                cols[fld.name] = f[fld.name].asstr()[...] if fld.name in _STR_COLUMNS else f[fld.name][...]
            attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in f.attrs.items()}
    except OSError as exc:
        raise MocaError(f"{path}: cannot be opened as HDF5 ({exc})") from None
    return BoxTable(**cols), attrs


def read_boxes_artifact(boxes_dir: Path, files: list) -> tuple[BoxTable, dict]:
    """The table of a `boxes` artifact and its input reference, refused unless made for these annotation files.

    Every file whose annotations lack tight boxes must be among the artifact's inputs, with the same sha256.
    """
    from ..artifacts import input_ref, read_manifest

    boxes_dir = Path(boxes_dir)
    manifest = read_manifest(boxes_dir, "boxes")
    recorded = {i["role"]: i for i in manifest.get("inputs", [])}
    for f in files:
        rec = recorded.get(f.name)
        if rec is None:
            if (~f.annotations.has_tight).any():
                raise MocaError(f"{boxes_dir}: made without {f.name}, and {f.path} has annotations without "
                                f"bbox2D_tight; run moca3d boxfill on the same annotation files")
            continue
        current = input_ref(f.name, f.path)["id"]
        if rec["id"] != current:
            raise MocaError(f"{boxes_dir}: made for another {f.name} ({rec['path']}, {rec['id'][7:19]}) than "
                            f"{f.path} ({current[7:19]}); rerun moca3d boxfill on these annotation files")
    table, _ = read_box_table(boxes_dir / BOXES_FILE)
    return table, input_ref("boxes", boxes_dir, "boxes")
