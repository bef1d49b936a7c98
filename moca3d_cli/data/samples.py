"""`prepared/samples.h5`: the training/eval table, one row per kept annotation (docs/formats.md).

Rows reference an image table (`images/` group) by `image_index`; training, feature caching and
evaluation read this file, never the annotation JSON.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from ..artifacts import read_manifest
from ..errors import MocaError
from .paths import image_path

SAMPLES_FILE = "samples.h5"

# Row datasets: name -> (dtype, per-row shape). Strings are stored as variable-length UTF-8.
ROW_FIELDS = {
    "ann_id": (np.int64, ()),
    "image_index": (np.int64, ()),
    "dataset": (str, ()),
    "split": (str, ()),
    "corners_norm": (np.float32, (8, 2)),
    "box_norm": (np.float32, (4,)),
    "depth_virtual": (np.float32, (8,)),
    "depth_m": (np.float32, (8,)),
    "K": (np.float32, (3, 3)),
    "bbox3d_cam": (np.float32, (8, 3)),
    "corner_order": (np.int8, (8,)),
    "letterbox": (np.float32, (4,)),
    "box_px": (np.float32, (4,)),
    "box_source": (str, ()),
    "category": (str, ()),
}
# Row fields that files written before them lack: read as this value (the category-size baseline then skips).
OPTIONAL_ROW_FIELDS = {"category": ""}
IMAGE_FIELDS = {
    "file_path": (str, ()),
    "width": (np.int64, ()),
    "height": (np.int64, ()),
    "image_id": (np.int64, ()),
}


@dataclass
class Samples:
    """Kept annotations as arrays (M rows) plus the image table (I rows) they index into.

    corners_norm / box_norm are in [0, 1] of the letterbox frame, `letterbox_px` px square (canonical corner order);
    depth_virtual = max(Z, 1e-3)·H/f_y and depth_m = Z in the same order; bbox3d_cam stays in
    Omni3D vertex order and `bbox3d_cam[i, corner_order[i]]` is canonical; letterbox = scale,
    pad_left, pad_top, 0; box_px is the tight box in original pixels, box_source where it came from.
    """

    ann_id: np.ndarray
    image_index: np.ndarray
    dataset: np.ndarray
    split: np.ndarray
    corners_norm: np.ndarray
    box_norm: np.ndarray
    depth_virtual: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray
    bbox3d_cam: np.ndarray
    corner_order: np.ndarray
    letterbox: np.ndarray
    box_px: np.ndarray
    box_source: np.ndarray
    file_path: np.ndarray
    width: np.ndarray
    height: np.ndarray
    image_id: np.ndarray
    images_root: str
    letterbox_px: int   # the frame's side in pixels: the recipe's model.input_size at prepare time
    category: np.ndarray | None = None   # (M,) the annotation's category_name ("" where not recorded)
    confine_symlinks: bool = False   # prepare.confine_symlinks: image symlinks may not lead out of images_root

    def __post_init__(self) -> None:
        if self.category is None:
            self.category = np.full(len(self.ann_id), OPTIONAL_ROW_FIELDS["category"], dtype=str)

    def __len__(self) -> int:
        return int(self.ann_id.shape[0])

    @property
    def num_images(self) -> int:
        return int(self.file_path.shape[0])

    def of_sources(self, datasets: list[str], key: str, source: str) -> np.ndarray:
        """(N,) bool: the rows of the sources a recipe's `key` (e.g. `eval.datasets`) names, all for an empty
        list; a name with no rows here is an error naming `source` and `key`, not an empty run."""
        if not datasets:
            return np.ones(len(self), dtype=bool)
        present = sorted(set(self.dataset.tolist()))
        missing = [d for d in datasets if d not in present]
        if missing:
            raise MocaError(f"{source}: {key} names '{missing[0]}', which has no samples here "
                            f"(sources present: {', '.join(present)})")
        return np.isin(self.dataset, datasets)

    def select(self, rows) -> "Samples":
        """Rows by boolean mask or indices; the image table is kept whole so image_index stays valid."""
        rows = np.asarray(rows)
        if rows.dtype == bool and rows.shape != (len(self),):
            raise ValueError(f"mask has shape {rows.shape}, expected ({len(self)},)")
        return dataclasses.replace(self, **{name: getattr(self, name)[rows] for name in ROW_FIELDS})

    def image_path(self, row: int) -> Path:
        """The image file of one row under `images_root` (its file_path never climbs out of it)."""
        image = int(self.image_index[row])
        return image_path(self.images_root, str(self.file_path[image]), f"{SAMPLES_FILE}: image row {image}",
                          self.confine_symlinks)

    def validate(self) -> None:
        m, i = len(self), self.num_images
        for name, (_dtype, shape) in ROW_FIELDS.items():
            arr = getattr(self, name)
            if arr.shape != (m,) + shape:
                raise ValueError(f"samples field '{name}' has shape {arr.shape}, expected {(m,) + shape}")
        for name in IMAGE_FIELDS:
            if getattr(self, name).shape != (i,):
                raise ValueError(f"samples image field '{name}' has shape {getattr(self, name).shape}, expected ({i},)")
        if m and (self.image_index.min() < 0 or self.image_index.max() >= i):
            raise ValueError("samples field 'image_index' points outside the image table")


def _write(group: h5py.Group, name: str, values: np.ndarray, dtype) -> None:
    if dtype is str:
        group.create_dataset(name, data=np.asarray(values, dtype=object), dtype=h5py.string_dtype("utf-8"))
    else:
        arr = np.ascontiguousarray(values, dtype=dtype)
        chunks = (min(len(arr), 65536),) + arr.shape[1:] if len(arr) else None
        group.create_dataset(name, data=arr, chunks=chunks)


def check_finite(samples: Samples) -> None:
    """Every float row field finite: a NaN/inf target trains on silently, so it is a bug of the producer."""
    for name, (dtype, _) in ROW_FIELDS.items():
        if dtype is np.float32:
            arr = getattr(samples, name)
            bad = ~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise ValueError(f"samples field '{name}' is not finite in {int(bad.sum())} rows "
                                 f"(first: annotation {int(samples.ann_id[i])}); refusing to write it")


def write_samples(path: Path, samples: Samples) -> None:
    """Write the table to `path` (HDF5); `images_root` becomes a root attribute."""
    samples.validate()
    check_finite(samples)
    with h5py.File(path, "w") as f:
        f.attrs["images_root"] = str(samples.images_root)
        f.attrs["letterbox_px"] = int(samples.letterbox_px)
        f.attrs["confine_symlinks"] = bool(samples.confine_symlinks)
        for name, (dtype, _) in ROW_FIELDS.items():
            _write(f, name, getattr(samples, name), dtype)
        images = f.create_group("images")
        for name, (dtype, _) in IMAGE_FIELDS.items():
            _write(images, name, getattr(samples, name), dtype)


def _read(group: h5py.Group, name: str, dtype, path: Path) -> np.ndarray:
    """One dataset, its stored type checked: a float field stored as integers (depth_m as int16) would be
    cast without a word and score absurd depth errors; a number stored as text would not cast at all."""
    where = f"{group.name.rstrip('/')}/{name}"
    if name not in group:
        raise MocaError(f"{path}: dataset '{where}' missing; rebuild it with `moca3d prepare`")
    ds = group[name]
    stored, where = ds.dtype, where.lstrip("/")
    if dtype is str:
        if h5py.check_string_dtype(stored) is None:
            raise MocaError(f"{path}: field '{where}' is stored as {stored}, not text; rebuild it with "
                            f"`moca3d prepare`")
        return np.asarray(ds.asstr()[...], dtype=str)
    want = np.dtype(dtype).kind
    if stored.kind != want and not (want == "i" and stored.kind == "u"):
        raise MocaError(f"{path}: field '{where}' is stored as {stored}, expected {np.dtype(dtype).name}; "
                        f"rebuild it with `moca3d prepare`")
    return np.asarray(ds[...], dtype=dtype)


# Fields every value of which is > 0 in a prepared row (prepare drops the annotations that fail): name -> the fault.
_POSITIVE = {
    "depth_m": "a corner depth <= 0 (prepare drops corners at or behind the camera)",
    "depth_virtual": "a virtual depth <= 0",
}


def _first_bad(samples: Samples) -> tuple[str, np.ndarray, str] | None:
    """(field, bad-row mask, what is wrong) of the first field some row of which no prepare could write."""
    for name, (dtype, _) in ROW_FIELDS.items():
        if dtype is np.float32:
            arr = getattr(samples, name)
            bad = ~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1)
            if bad.any():
                return name, bad, "not finite"
    for name, what in _POSITIVE.items():
        bad = (getattr(samples, name) <= 0).any(axis=1)
        if bad.any():
            return name, bad, what
    K = samples.K
    bad = (K[:, 0, 0] <= 0) | (K[:, 1, 1] <= 0) | (np.abs(K[:, 2] - (0, 0, 1)) > 1e-6).any(axis=1)
    if bad.any():
        return "K", bad, "not a camera (fx, fy > 0, last row [0, 0, 1])"
    if (samples.letterbox[:, 0] <= 0).any():
        return "letterbox", samples.letterbox[:, 0] <= 0, "a letterbox scale <= 0"
    return None


def check_values(samples: Samples, path: Path) -> None:
    """One MocaError line naming the field and the first row (and its annotation) whose value no prepare
    writes: not finite, a depth <= 0, a K that is no camera, an image size <= 0. NaN corners would crash
    the eval drawing; a negative depth would score as an absurd error."""
    found = _first_bad(samples)
    if found is not None:
        name, bad, what = found
        i = int(np.flatnonzero(bad)[0])
        raise MocaError(f"{path}: field '{name}' row {i} (annotation {int(samples.ann_id[i])}) is {what}, and "
                        f"{int(bad.sum())} rows in all; rebuild it with `moca3d prepare`")
    for name in ("width", "height"):
        bad = getattr(samples, name) <= 0
        if bad.any():
            raise MocaError(f"{path}: field 'images/{name}' row {int(np.flatnonzero(bad)[0])} is not a positive "
                            f"size; rebuild it with `moca3d prepare`")


def read_samples(prepared_dir_or_h5: str | Path, split: str | None = None) -> Samples:
    """The samples of a prepared artifact (its directory, checked by manifest, or the .h5 itself).

    With `split`, only that split's rows; the image table is unchanged.
    """
    path = Path(prepared_dir_or_h5)
    if path.is_dir():
        read_manifest(path, "prepared")
        path = path / SAMPLES_FILE
    if not path.is_file():
        raise MocaError(f"{path}: not found; pass a prepared directory made by `moca3d prepare`")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise MocaError(f"{path}: not a readable HDF5 file ({exc})") from None
    with f:
        if "images" not in f:
            raise MocaError(f"{path}: group 'images' missing; rebuild it with `moca3d prepare`")
        rows = {name: _read(f, name, dtype, path) for name, (dtype, _) in ROW_FIELDS.items()
                if name in f or name not in OPTIONAL_ROW_FIELDS}
        m = len(rows["ann_id"])
        rows.update({name: np.full(m, fill, dtype=str) for name, fill in OPTIONAL_ROW_FIELDS.items()
                     if name not in rows})
        images = {name: _read(f["images"], name, dtype, path) for name, (dtype, _) in IMAGE_FIELDS.items()}
        root = f.attrs.get("images_root")
        if root is None:
            raise MocaError(f"{path}: root attribute 'images_root' missing; rebuild it with `moca3d prepare`")
        size = f.attrs.get("letterbox_px")
        confine = f.attrs.get("confine_symlinks", False)    # absent: made before the option existed
        if size is None:
            raise MocaError(f"{path}: root attribute 'letterbox_px' missing (made before it was recorded); "
                            f"rebuild it with `moca3d prepare`")
    samples = Samples(**rows, **images, images_root=str(root), letterbox_px=int(size),
                      confine_symlinks=bool(confine))
    try:
        samples.validate()
    except ValueError as exc:
        raise MocaError(f"{path}: {exc}") from None
    check_values(samples, path)
    if split is not None:
        present = sorted(set(samples.split.tolist()))
        if split not in present:
            raise MocaError(f"{path}: no samples in split '{split}' (splits present: {', '.join(present) or 'none'})")
        samples = samples.select(samples.split == split)
    return samples
