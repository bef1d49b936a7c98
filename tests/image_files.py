"""Empty image files at the `file_path`s of an annotation JSON: prepare drops annotations whose image is not
under --images-root, and these cases need only the files to exist (prepare never decodes them)."""

import json
from pathlib import Path


def touch_images(annotations: Path | dict, root: Path) -> Path:
    """`annotations`: an Omni3D JSON file or its parsed content."""
    data = annotations if isinstance(annotations, dict) else json.loads(Path(annotations).read_text())
    for image in data["images"]:
        path = Path(root) / image["file_path"]
        path.parent.mkdir(parents=True, exist_ok=True)
        path.touch()
    return Path(root)
