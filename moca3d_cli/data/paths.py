"""Image paths from annotation records, kept inside `--images-root`.

An Omni3D `file_path` is data: `../../etc/x.jpg`, an absolute path or a symlink that points out of
the root would make prepare and cache-features read files the user never meant to hand over, and a
device file (`/dev/zero`) would never end. Every place that opens an image from a record goes
through `image_path`.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np

from ..errors import MocaError


def image_path(root: Path | str, file_path: str, source: str) -> Path:
    """`root / file_path`, resolved through symlinks; MocaError when it leaves `root` or exists as
    something other than a regular file. A path that does not exist is returned for the reader to report.

    `source` names the record in the error, e.g. "KITTI_train.json: image 12".
    """
    root = Path(root).resolve()
    resolved = (root / file_path).resolve(strict=False)
    if not resolved.is_relative_to(root):
        raise MocaError(f"{source}: file_path {file_path!r} resolves to {resolved}, outside the images root "
                        f"{root}; file_path must be a relative path that stays inside --images-root")
    try:
        mode = resolved.stat().st_mode
    except OSError:
        return resolved
    if not stat.S_ISREG(mode):
        raise MocaError(f"{source}: file_path {file_path!r} is not a regular file ({resolved})")
    return resolved


def image_paths(root: Path | str, file_paths, source: str) -> list[Path]:
    """`image_path` for each of `file_paths`, checked all before any is read; `source` names their file."""
    return [image_path(root, str(p), f"{source}: image row {i}") for i, p in enumerate(file_paths)]


def image_file_faults(root: Path | str, file_paths) -> dict[str, np.ndarray]:
    """Per image row, whether its `file_path` leaves `root` once symlinks are followed
    (`image_outside_root`) or names no regular file there (`image_not_found`) — prepare's counted drops,
    so a prepared artifact never lists a path outside its root or one no later stage can open."""
    real_root = os.path.realpath(root)
    prefix = real_root.rstrip(os.sep) + os.sep
    outside = np.zeros(len(file_paths), dtype=bool)
    missing = np.zeros(len(file_paths), dtype=bool)
    for i, file_path in enumerate(file_paths):
        if not file_path:
            continue  # bad_file_path already drops it
        real = os.path.realpath(os.path.join(real_root, file_path))
        if not real.startswith(prefix):
            outside[i] = True
            continue
        try:
            missing[i] = not stat.S_ISREG(os.stat(real).st_mode)
        except (OSError, ValueError):  # ValueError: a NUL in the path
            missing[i] = True
    return {"image_outside_root": outside, "image_not_found": missing}
