"""Image paths from annotation records, kept inside `--images-root`.

An Omni3D `file_path` is data: `../../etc/x.jpg` or an absolute path would make prepare and cache-features
read files the user never meant to hand over, and a device file (`/dev/zero`) would never end. So a
`file_path` is judged as written: absolute, or climbing out of the root once `..` is normalised away
lexically, it is refused. Symlinks inside the root are the root owner's own: Omni3D's and Cube R-CNN's set-up
puts each source into `datasets/` as one (`ln -s /data/KITTI_object datasets/KITTI_object`), and mounted
datasets are symlinks on most clusters, so they are followed wherever they point. `confine_symlinks=True`
(`prepare.confine_symlinks`, for a root untrusted people can write to) also refuses a path whose symlinks
lead out of the root. Every place that opens an image from a record goes through `image_path`.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np

from ..errors import MocaError


def lexical_fault(file_path: str) -> str | None:
    """Why `file_path`, as written, is not a path inside a root (absolute, or `..` climbing out), or None."""
    if os.path.isabs(file_path):
        return "is absolute"
    normal = os.path.normpath(file_path)
    if normal == ".." or normal.startswith(".." + os.sep):
        return "climbs out with '..'"
    return None


def image_path(root: Path | str, file_path: str, source: str, confine_symlinks: bool = False) -> Path:
    """`root / file_path` (normalised, symlinks kept as written); MocaError when `file_path` leaves `root` as
    written (or, with `confine_symlinks`, once symlinks are followed) or exists as something other than a
    regular file. A path that does not exist is returned for the reader to report.

    `source` names the record in the error, e.g. "KITTI_train.json: image 12".
    """
    root = Path(root)
    fault = lexical_fault(file_path)
    if fault is not None:
        raise MocaError(f"{source}: file_path {file_path!r} {fault}, outside the images root {root}; file_path "
                        f"must be a relative path that stays inside --images-root")
    path = root / os.path.normpath(file_path)
    if confine_symlinks:
        real_root, real = root.resolve(), path.resolve(strict=False)
        if not real.is_relative_to(real_root):
            raise MocaError(f"{source}: file_path {file_path!r} resolves to {real}, outside the images root "
                            f"{real_root} (prepare.confine_symlinks is on: symlinks may not lead out of it)")
    try:
        mode = path.stat().st_mode
    except (OSError, ValueError):
        return path
    if not stat.S_ISREG(mode):
        raise MocaError(f"{source}: file_path {file_path!r} is not a regular file ({path})")
    return path


def image_paths(root: Path | str, file_paths, source: str, confine_symlinks: bool = False) -> list[Path]:
    """`image_path` for each of `file_paths`, checked all before any is read; `source` names their file."""
    return [image_path(root, str(p), f"{source}: image row {i}", confine_symlinks) for i, p in enumerate(file_paths)]


def image_file_faults(root: Path | str, file_paths, confine_symlinks: bool = False) -> dict[str, np.ndarray]:
    """Per image row, whether its `file_path` leaves `root` (`image_outside_root`: as written, or with
    `confine_symlinks` once symlinks are followed) or names no regular file there (`image_not_found`) —
    prepare's counted drops, so a prepared artifact never lists a path outside its root or one no later stage
    can open. One `stat` per image (two path operations with `confine_symlinks`): no more than reading the
    JSON costs."""
    root = os.fspath(root)
    real_root = os.path.realpath(root) if confine_symlinks else root
    prefix = real_root.rstrip(os.sep) + os.sep
    outside = np.zeros(len(file_paths), dtype=bool)
    missing = np.zeros(len(file_paths), dtype=bool)
    join, normpath, isabs, is_reg = os.path.join, os.path.normpath, os.path.isabs, stat.S_ISREG
    climb = ".." + os.sep
    for i, file_path in enumerate(file_paths):
        if not file_path:
            continue  # bad_file_path already drops it
        normal = normpath(file_path)
        if isabs(file_path) or normal == ".." or normal.startswith(climb):
            outside[i] = True
            continue
        path = join(real_root, normal)
        if confine_symlinks and not os.path.realpath(path).startswith(prefix):
            outside[i] = True
            continue
        try:
            missing[i] = not is_reg(os.stat(path).st_mode)
        except (OSError, ValueError):  # ValueError: a NUL in the path
            missing[i] = True
    return {"image_outside_root": outside, "image_not_found": missing}
