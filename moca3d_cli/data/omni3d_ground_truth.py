"""The ground truth Omni3D-format predictions are scored against: the prepared split's images and
categories, and Omni3D's test files as its evaluator reads them (Cube R-CNN's `is_ignore` flags, the
truncated projected 2D box it matches with, the centre depth its near/medium/far ranges use).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import MocaError
from .omni3d import parse_json


def split_index(prepared: Path, split: str) -> tuple[dict[int, dict], dict[int, int], dict[int, str]]:
    """The images of `split` in the prepared artifact's annotation files by id (their records; images
    whose annotations were all dropped included), each kept annotation's category_id, and the
    categories' names by id."""
    files = sorted((Path(prepared) / "annotations").glob(f"*_{split}.json"))
    images: dict[int, dict] = {}
    category: dict[int, int] = {}
    names: dict[int, str] = {}
    for f in files:
        data = parse_json(f)
        images.update((int(im["id"]), im) for im in data.get("images", []))
        category.update((int(a["id"]), int(a["category_id"])) for a in data.get("annotations", []))
        names.update((int(c["id"]), str(c.get("name", c["id"]))) for c in data.get("categories", []))
    return images, category, names


def _omni3d_box_xyxy(ann: dict) -> list | None:
    """The GT 2D box Omni3D's evaluator scores with (TRUNC_2D_BOXES on): the truncated projected box,
    else the projected one, else the tight one; None when none is given."""
    for key in ("bbox2D_trunc", "bbox2D_proj", "bbox2D_tight"):
        box = ann.get(key)
        if isinstance(box, list) and len(box) == 4 and not all(v == -1 for v in box):
            return [float(v) for v in box]
    return None


def _ignored(ann: dict, box: list, image_height: float, rules: dict) -> bool:
    """Cube R-CNN's `is_ignore` with the given thresholds (missing fields pass, as -1 does there)."""
    if ann.get("behind_camera", False) or not ann.get("valid3D", True):
        return True
    dims = ann.get("dimensions", [1, 1, 1])
    height = box[3] - box[1]
    return bool(min(dims) <= 0 or ann.get("center_cam", [0, 0, 0])[2] > rules["max_depth_m"]
                or ann.get("lidar_pts", -1) == 0 or ann.get("segmentation_pts", -1) == 0
                or ann.get("depth_error", -1) > 0.5
                or height <= rules["min_height_frac"] * image_height
                or height >= rules["max_height_frac"] * image_height
                or 0 <= rules["truncation_max"] <= ann.get("truncation", -1)
                or 0 <= ann.get("visibility", -1) <= rules["visibility_min"])


def ap_ground_truth(prepared: Path, split: str, ann_id: np.ndarray, rules: dict,
                    tight_box_px: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per annotation of `ann_id`: Omni3D's ignore flag under `rules` (truncation_max, visibility_min,
    min_height_frac, max_height_frac, max_depth_m), its centre depth (m) and the 2D box its evaluator
    uses (x1, y1, x2, y2 px; the tight box where the file has no other)."""
    wanted = {int(a): i for i, a in enumerate(np.asarray(ann_id).tolist())}
    ignore = np.zeros(len(wanted), dtype=bool)
    depth = np.full(len(wanted), np.nan)
    box = np.asarray(tight_box_px, dtype=np.float64).copy()
    for f in sorted((Path(prepared) / "annotations").glob(f"*_{split}.json")):
        data = parse_json(f)
        heights = {int(im["id"]): float(im["height"]) for im in data.get("images", [])}
        for ann in data.get("annotations", []):
            i = wanted.get(int(ann["id"]))
            if i is None:
                continue
            own = _omni3d_box_xyxy(ann)
            if own is not None:
                box[i] = own
            ignore[i] = _ignored(ann, list(box[i]), heights.get(int(ann["image_id"]), np.inf), rules)
            if isinstance(ann.get("center_cam"), list):
                depth[i] = float(ann["center_cam"][2])
    return ignore, depth, box


@dataclass
class TestGroundTruth:
    """N annotations of Omni3D's test files as its evaluator scores them (module `omni3d_test_gt`)."""

    image: np.ndarray           # (N,) image id
    category: np.ndarray        # (N,) category id
    box_px: np.ndarray          # (N, 4) x1, y1, x2, y2: truncated projected, else projected, else tight
    bbox3d_cam: np.ndarray      # (N, 8, 3) m, Omni3D vertex order; NaN where the file has none
    depth_m: np.ndarray         # (N,) centre z
    ignore: np.ndarray          # (N,) Omni3D's ignore flag
    image_source: dict          # every image id of the files -> its source
    files: list                 # the files read


def raw_test_files(prepared: Path, split: str) -> list[tuple[str, Path]]:
    """(source, path) of the Omni3D files prepare read for `split`, from its manifest's inputs (role
    `<Source>_<split>`), each checked to be the file prepare read (its sha256)."""
    from ..artifacts import fingerprint, read_manifest

    manifest = read_manifest(Path(prepared), "prepared")
    out = []
    hint = "put it back, or score against the prepared subset (eval.ap_ground_truth=prepared)"
    for inp in manifest.get("inputs", []):
        role, path, rid = inp["role"], Path(inp["path"]), inp["id"]
        if not role.endswith(f"_{split}") or not rid.startswith("sha256:"):
            continue
        if not path.is_file():
            raise MocaError(f"{path}: the Omni3D file of split '{split}' that prepare read (input '{role}' of "
                            f"{Path(prepared) / 'manifest.json'}) is not there; {hint}")
        if "sha256:" + fingerprint(path) != rid:
            raise MocaError(f"{path}: changed since prepare read it (input '{role}' of "
                            f"{Path(prepared) / 'manifest.json'}); {hint}")
        out.append((role[: -len(split) - 1], path))
    if not out:
        raise MocaError(f"{Path(prepared) / 'manifest.json'}: records no Omni3D file of split '{split}'; "
                        f"score against the prepared subset (eval.ap_ground_truth=prepared)")
    return out


def _finite(value, n: int) -> np.ndarray | None:
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    return arr if arr.size == n and np.isfinite(arr).all() else None


def _test_annotation(ann: dict, name: str, height: float, rules: dict, ignore_names: set):
    """(2D box, 3D box, centre depth, ignore) of one raw annotation; a value it cannot read is an
    ignored GT (prepare dropped it as bad_<field>; Omni3D could not score it either)."""
    box = _omni3d_box_xyxy(ann)
    box = _finite(box, 4) if box is not None else None
    box3d = _finite(ann.get("bbox3D_cam"), 24)
    centre = _finite(ann.get("center_cam"), 3)
    depth = centre[2] if centre is not None else (box3d.reshape(8, 3)[:, 2].mean() if box3d is not None else np.nan)
    try:
        ignored = name in ignore_names or box is None or box3d is None or _ignored(ann, list(box), height, rules)
    except (TypeError, ValueError):
        ignored = True
    return (np.full(4, np.nan) if box is None else box, np.full((8, 3), np.nan) if box3d is None
            else box3d.reshape(8, 3), float(depth), ignored)


def omni3d_test_gt(files: list[tuple[str, Path]], rules: dict, ignore_names: list[str],
                   categories: list[str] | None) -> TestGroundTruth:
    """Every annotation of the raw files with Cube R-CNN's `is_ignore` under `rules` (an ignore name
    is an ignored GT too); with `categories` (the model's thing_classes, Cube R-CNN's CATEGORY_NAMES)
    annotations of other categories are left out, as its test loader drops them."""
    cols: dict[str, list] = {k: [] for k in ("image", "category", "box", "box3d", "depth", "ignore")}
    image_source: dict[int, str] = {}
    ignore_set = set(ignore_names)
    for source, path in files:
        data = parse_json(path)
        heights = {}
        for im in data.get("images", []):
            image_source[int(im["id"])] = source
            heights[int(im["id"])] = float(im.get("height", np.inf))
        cat_names = {int(c["id"]): str(c.get("name", c["id"])) for c in data.get("categories", [])}
        for ann in data.get("annotations", []):
            name = str(ann.get("category_name", cat_names.get(int(ann["category_id"]), "")))
            if categories is not None and name not in categories and name not in ignore_set:
                continue
            values = _test_annotation(ann, name, heights.get(int(ann["image_id"]), np.inf), rules, ignore_set)
            for key, v in zip(cols, (int(ann["image_id"]), int(ann["category_id"]), *values), strict=True):
                cols[key].append(v)
    return TestGroundTruth(np.array(cols["image"], np.int64), np.array(cols["category"], np.int64),
                           np.array(cols["box"], np.float64).reshape(-1, 4),
                           np.array(cols["box3d"], np.float64).reshape(-1, 8, 3), np.array(cols["depth"], np.float64),
                           np.array(cols["ignore"], bool), image_source, [str(p) for _, p in files])


def split_image_sources(prepared: Path, split: str) -> dict[int, str]:
    """Every image id of `split` with its source (the annotation file's <Source>_<split>.json)."""
    out: dict[int, str] = {}
    for f in sorted((Path(prepared) / "annotations").glob(f"*_{split}.json")):
        source = f.name[: -len(f"_{split}.json")]
        out.update((int(im["id"]), source) for im in parse_json(f).get("images", []))
    return out
