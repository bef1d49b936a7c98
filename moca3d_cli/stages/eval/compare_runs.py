"""The eval runs that `moca3d compare` sets side by side, read and checked to be comparable.

Each run gives its model's row (its checkpoint or predictions file name, or `--label`), a Cube
checkpoint also its box's row, and the first run the baseline's row. Runs scored on different
prepared data or splits are refused; two prepared artifacts whose files are byte-identical are the
same data.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ...artifacts import read_manifest
from ...errors import MocaError
from ...text import printable

AP_FILE = "ap.json"      # ap.AP_FILE (not imported: compare needs none of eval's dependencies)


@dataclass
class Row:
    name: str
    run: Path
    summary: dict          # {"datasets": {...}, "total": {...}}
    extra: int = 0         # detections that matched no GT (Omni3D-format runs)
    baseline: bool = False  # shown for context, never ranked
    ap: dict | None = None  # ap.json's {"datasets", "total"} when the run was scored with --ap


def row_label(text: str) -> str:
    """A row's name as every format starts from it (a label, a file name): the one place names are made. It is
    shown in a terminal and written into .md/.tex/.csv, so control characters are escaped."""
    return printable(str(text))


def _read_run(run: Path) -> tuple[dict, dict]:
    manifest = read_manifest(run, "eval")
    path = run / "metrics.json"
    try:
        metrics = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise MocaError(f"{path}: cannot read the eval metrics ({exc})") from None
    return manifest, metrics


def _read_ap(run: Path) -> dict | None:
    path = run / AP_FILE
    if not path.is_file():
        return None
    try:
        ap = json.loads(path.read_text())
        return {"datasets": ap["datasets"], "total": ap["total"]}
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise MocaError(f"{path}: cannot read the run's AP ({type(exc).__name__}: {exc})") from None


def _prepared_ref(run: Path, manifest: dict) -> dict:
    refs = [i for i in manifest.get("inputs", []) if i.get("role") == "prepared"]
    if not refs:
        raise MocaError(f"{run / 'manifest.json'}: records no prepared input; not an eval run of this tool")
    return refs[0]


def _prepared_data(ref: dict) -> tuple | None:
    """The prepared artifact's files as its manifest lists them (path, sha256), when it is still the one
    the run was scored on (its id) and every file has its checksum: two artifacts with the same files
    are the same data, whatever params made them (report.json, the drop counts, aside)."""
    try:
        manifest = read_manifest(Path(ref["path"]), "prepared")
    except MocaError:
        return None
    outputs = manifest.get("outputs", [])
    if manifest.get("id") != ref["id"] or not outputs or any("sha256" not in o for o in outputs):
        return None
    return tuple(sorted((o["path"], o["sha256"]) for o in outputs if o["path"] != "report.json"))


def _check_same(run: Path, key: tuple, first: tuple) -> None:
    (ref, split), (first_run, first_ref, first_split) = key, first
    data = _prepared_data(ref)
    if ref["id"] != first_ref["id"] and (data is None or data != _prepared_data(first_ref)):
        raise MocaError(f"compare: {run} was scored on prepared artifact {ref['id']}, {first_run} on "
                        f"{first_ref['id']}, and their files differ (or are gone); compare runs of one prepared "
                        f"artifact")
    if split != first_split:
        raise MocaError(f"compare: {run} was scored on split '{split}', {first_run} on '{first_split}' (prepared "
                        f"artifact {ref['id']}); compare runs of one split")


def collect_rows(runs: list[Path], baseline: bool = True, labels: list[str] | None = None) -> list[Row]:
    """The table rows of the runs, after checking they were all scored on one prepared artifact and split."""
    if not runs:
        raise MocaError("compare: give at least one eval run directory")
    if labels and len(labels) != len(runs):
        raise MocaError(f"compare: {len(labels)} --label given for {len(runs)} runs; give one per run, in order")
    rows: list[Row] = []
    first = None
    for k, run in enumerate(map(Path, runs)):
        manifest, metrics = _read_run(run)
        key = (_prepared_ref(run, manifest), metrics.get("split"))
        if first is None:
            first = (run, *key)
        _check_same(run, key, first)
        name = row_label(labels[k] if labels else metrics.get("model_name") or Path(metrics["source"]["path"]).name)
        extra = int((metrics.get("matching") or {}).get("n_extra", 0))
        rows.append(Row(name, run, {"datasets": metrics["datasets"], "total": metrics["total"]}, extra,
                        ap=_read_ap(run)))
        if "cube" in metrics:
            rows.append(Row(row_label(f"{name} (Cube box)"), run, metrics["cube"], extra))
    names = [r.name for r in rows]
    for r in rows:                               # two runs of checkpoints called best.safetensors
        if names.count(r.name) > 1:
            r.name = row_label(f"{r.name} [{r.run.name}]")
    if baseline:
        _, metrics = _read_run(Path(runs[0]))
        rows.append(Row(row_label(f"{metrics['baseline']['name']} baseline"), Path(runs[0]), metrics["baseline"],
                        baseline=True))
    return rows
