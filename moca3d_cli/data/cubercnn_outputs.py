"""What Cube R-CNN leaves in its output folder for `moca3d eval`: the `instances_predictions.pth` files
(OUTPUT_DIR/inference/<iter>/<dataset>/, one per test set) and the `category_meta.json` whose
`thing_classes` name the contiguous category ids those files write.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import MocaError, where
from .omni3d import parse_json

CATEGORY_META = "category_meta.json"
DATASET_IDS = "dataset_ids"          # eval.omni3d_categories: the file writes the GT's own category ids
PREDICTIONS_FILE = "instances_predictions.pth"


def meta_search_folders(path: Path) -> list[Path]:
    """Where a category_meta.json is looked for: the file's folder and each one above it up to Cube
    R-CNN's output folder, the parent of the nearest `inference` folder (it writes OUTPUT_DIR/
    inference/<iter>/<dataset>/instances_predictions.pth and, before, OUTPUT_DIR/inference/<dataset>/);
    with no `inference` folder on the path, the file's folder and its parent (the flat layout)."""
    parents = list(Path(path).resolve().parents)
    names = [p.name for p in parents]
    return parents[: names.index("inference") + 2] if "inference" in names else parents[:2]


def find_category_meta(path: Path, given: str | None, search: bool = True) -> Path | None:
    """`given` (eval.omni3d_categories), else (with `search`) the first category_meta.json of
    `meta_search_folders`; None when there is none or `given` is DATASET_IDS."""
    if given == DATASET_IDS:
        return None
    if given:
        if not Path(given).is_file():
            raise MocaError(f"eval.omni3d_categories: {given} not found (Cube R-CNN's category_meta.json, or "
                            f"{DATASET_IDS} for a file that writes the dataset's category ids)")
        return Path(given)
    for folder in meta_search_folders(path) if search else []:
        if (folder / CATEGORY_META).is_file():
            return folder / CATEGORY_META
    return None


def predictions_files(given: list[Path]) -> list[Path]:
    """The files of `--predictions`: each file as given; a folder gives every instances_predictions.pth
    under it (Cube R-CNN's inference/<iter>/ holds one per test set), in path order."""
    files: list[Path] = []
    for p in map(Path, given):
        if p.is_dir():
            found = sorted(p.rglob(PREDICTIONS_FILE))
            if not found:
                raise MocaError(f"{p}: a folder with no {PREDICTIONS_FILE} under it (Cube R-CNN writes "
                                f"OUTPUT_DIR/inference/<iter>/<dataset>/{PREDICTIONS_FILE}); give the files")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise MocaError(f"{p}: predictions file not found")
    if len({f.resolve() for f in files}) < len(files):
        raise MocaError(f"--predictions: {files[0]} and the others name one file twice; give each once")
    return files


def read_category_meta(path: Path) -> list[str]:
    """The contiguous ids' names (`thing_classes`) of a Cube R-CNN category_meta.json."""
    data = parse_json(path)
    names = data.get("thing_classes") if isinstance(data, dict) else None
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise MocaError(f"{where(path, None, 'thing_classes')}: expected a list of category names "
                        f"(Cube R-CNN's category_meta.json)")
    return names


def category_meta(names_by_id: dict[int, str]) -> dict:
    """Cube R-CNN's category_meta.json for these categories: contiguous ids in ascending dataset id."""
    ids = sorted(names_by_id)
    return {"thing_classes": [names_by_id[i] for i in ids],
            "thing_dataset_id_to_contiguous_id": {str(i): c for c, i in enumerate(ids)}}


