"""Artifact directories: manifest written last, content id, atomic publish, input checks, the chain.

Every stage writes one directory. `manifest.json` is written last (itself atomically), so a
directory without it is incomplete. Short stages build the whole directory in a temporary sibling
and rename it into place (`publish`, holding `locks.out_lock` throughout); long, resumable stages
(features, train) write in place and call `write_manifest` when they finish.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

from .. import __version__
from ..bounded import MAX_SMALL_BYTES, read_json
from ..errors import MocaError
from ..recipe_loader import to_dict
from .locks import out_lock
from .provenance import cached_sha256, environment, git_revision, sha256_file
from .writers import canonical_json, temp_sibling, write_json

MANIFEST = "manifest.json"
SCHEMAS = {"prepared": 1, "features": 1, "train": 1, "eval": 1, "predict": 1, "boxes": 1}


def artifact_id(kind: str, schema: int, params: Any, inputs: list[dict]) -> str:
    body = {"kind": kind, "schema": schema, "params": to_dict(params),
            "inputs": sorted((i["role"], i["id"]) for i in inputs)}
    return hashlib.sha256(canonical_json(body).encode()).hexdigest()


def fingerprint(path: Path) -> str:
    """sha256 of a plain input: a file, or a Hugging Face model folder (identified by its
    `model.safetensors`). Any other folder is refused: hashing every file under a mistyped `.` would
    read a whole dataset to say that it is not a checkpoint."""
    path = Path(path)
    if path.is_file():
        return cached_sha256(path)
    weights = path / "model.safetensors"
    if weights.is_file():
        return cached_sha256(weights)
    if path.is_dir():
        raise MocaError(f"{path}: a folder that is neither a moca3d artifact ({MANIFEST}) nor a model folder "
                        f"(model.safetensors); give the file itself")
    raise MocaError(f"{path}: not a regular file")


def input_ref(role: str, path: Path, kind: str | None = None) -> dict:
    """Reference to an input: an artifact directory by its manifest id, anything else by its sha256."""
    path = Path(path)
    if not path.exists():
        raise MocaError(f"{path}: not found (input '{role}')")
    if kind is not None or (path / MANIFEST).is_file():
        manifest = read_manifest(path, kind)
        return {"role": role, "path": str(path.resolve()), "id": manifest["id"], "kind": manifest["kind"]}
    return {"role": role, "path": str(path.resolve()), "id": "sha256:" + fingerprint(path)}


# What a stopped run of a long stage leaves behind, by which the folder can be continued with --resume.
_RESUMABLE = {"features": ("cache-features", ("*.progress.json", "features*.h5")),
              "train": ("train", ("checkpoints/last.state.pt",))}


def _incomplete(directory: Path, kind: str | None) -> str:
    """Advice for a folder without a manifest: the command that continues it, or a rerun that replaces it."""
    for k, (command, patterns) in _RESUMABLE.items():
        if kind in (None, k) and any(any(directory.glob(p)) for p in patterns):
            return (f"{directory}: incomplete {k} artifact (no {MANIFEST}: its run stopped part-way); continue it "
                    f"with `moca3d {command} ... --out {directory} --resume`")
    real = directory.resolve()
    if real == Path(real.anchor) or real == Path.home().resolve() or os.path.ismount(real):
        # never advise `--overwrite` for a folder that cannot be a stage's own output
        return f"{directory}: not a moca3d artifact (no {MANIFEST}); name an artifact folder a stage wrote"
    return (f"{directory}: incomplete artifact (no {MANIFEST}); rerun the stage that makes it with --out {directory} "
            f"--overwrite")


def _manifest_fault(manifest) -> str | None:
    """Why a parsed manifest cannot be used (`field ... why`), or None: types first, so no reader of it meets
    a list where a string belongs, and output paths relative and inside the artifact, so nothing reads or
    reports a file elsewhere (an `outputs` path `/etc/shadow`)."""
    if not isinstance(manifest, dict) or "kind" not in manifest or "id" not in manifest:
        return "not a moca3d manifest (fields 'kind' and 'id' missing)"
    for key in ("kind", "id"):
        if not isinstance(manifest[key], str):
            return f"field '{key}' must be a string, got {type(manifest[key]).__name__}"
    for key in ("inputs", "outputs"):
        if not isinstance(manifest.get(key, []), list):
            return f"field '{key}' must be a list, got {type(manifest[key]).__name__}"
    for i, inp in enumerate(manifest.get("inputs", [])):
        missing = [k for k in ("role", "path", "id") if not isinstance(inp, dict) or k not in inp]
        if missing:
            return f"inputs[{i}] has no '{missing[0]}'"
        wrong = [k for k in ("role", "path", "id", "kind") if k in inp and not isinstance(inp[k], str)]
        if wrong:
            return f"inputs[{i}] field '{wrong[0]}' must be a string"
    for i, out in enumerate(manifest.get("outputs", [])):
        if not isinstance(out, dict) or not isinstance(out.get("path"), str):
            return f"outputs[{i}] field 'path' must be a string"
        rel = Path(out["path"])
        if rel.is_absolute() or ".." in rel.parts or not rel.parts:
            return f"outputs[{i}] path {out['path']!r} is not a relative path inside the artifact"
        if "bytes" in out and (type(out["bytes"]) is not int or out["bytes"] < 0):
            return f"outputs[{i}] field 'bytes' must be a non-negative integer"
        shapes = out.get("shapes", {})
        if not isinstance(shapes, dict) or not all(isinstance(v, list) for v in shapes.values()):
            return f"outputs[{i}] field 'shapes' must map dataset names to lists"
    return None


def read_manifest(directory: Path, kind: str | None = None) -> dict:
    """The manifest of a complete artifact; a missing/incomplete/wrong-kind artifact is a MocaError."""
    directory = Path(directory)
    path = directory / MANIFEST
    if not directory.exists():
        raise MocaError(f"{directory}: no such artifact directory")
    if not path.is_file():
        raise MocaError(_incomplete(directory, kind))
    manifest = read_json(path, "manifest", MAX_SMALL_BYTES)
    fault = _manifest_fault(manifest)
    if fault is not None:
        raise MocaError(f"{path}: {fault}; the manifest is damaged, rebuild the artifact")
    if kind is not None and manifest["kind"] != kind:
        raise MocaError(f"{directory}: is a '{manifest['kind']}' artifact, expected '{kind}'")
    expected = SCHEMAS.get(manifest["kind"])
    if expected is not None and manifest.get("schema") != expected:
        raise MocaError(f"{path}: field 'schema' is {manifest.get('schema')}, this moca3d reads {expected}; "
                        f"rebuild the artifact with this version")
    return manifest


HDF5_SUFFIXES = (".h5", ".hdf5")


def _hdf5_shapes(path: Path) -> dict[str, list[int]]:
    import h5py

    shapes: dict[str, list[int]] = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: shapes.__setitem__(name, list(obj.shape))
                     if isinstance(obj, h5py.Dataset) else None)
    return shapes


def _outputs(directory: Path, hash_limit_bytes: int) -> list[dict]:
    out = []
    for p in sorted(directory.rglob("*")):
        if p.is_file() and p.name != MANIFEST:
            size = p.stat().st_size
            entry = {"path": str(p.relative_to(directory)), "bytes": size}
            if size <= hash_limit_bytes:
                entry["sha256"] = sha256_file(p)
            if p.suffix in HDF5_SUFFIXES:
                entry["shapes"] = _hdf5_shapes(p)   # so `status` can tell a damaged store cheaply
            out.append(entry)
    return out


def write_manifest(directory: Path, kind: str, params: Any, inputs: list[dict], stats: dict | None = None,
                   hash_limit_bytes: int = 1 << 30, extra: dict | None = None, identity: Any = None) -> dict:
    """Write `manifest.json` (atomically, last). Outputs larger than `hash_limit_bytes` get size only.
    `identity`: the params that shaped the outputs, when not all of `params` did (the id is of them;
    `params` are recorded whole)."""
    directory = Path(directory)
    schema = SCHEMAS[kind]
    manifest = {
        "kind": kind,
        "schema": schema,
        "id": artifact_id(kind, schema, params if identity is None else identity, inputs),
        "params": to_dict(params),
        "inputs": inputs,
        "outputs": _outputs(directory, hash_limit_bytes),
        "code": {"version": __version__, "git": git_revision()},
        "env": environment(),
        "stats": stats or {},
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    if extra:
        manifest.update(extra)
    write_json(directory / MANIFEST, manifest, indent=2, default=str)
    return manifest


@dataclass
class Publication:
    """A stage's output in the making: write files under `path`, set `stats`, then leave the block."""

    path: Path
    final: Path
    kind: str
    params: Any
    inputs: list[dict]
    stats: dict = field(default_factory=dict)
    manifest: dict | None = None


@contextmanager
def publish_dir(out: Path, overwrite: bool = False) -> Iterator[Path]:
    """Build a folder in a temporary sibling (yielded) and rename it onto `out` only if the block
    succeeds, holding `out_lock(out)` throughout. An existing non-empty `out` needs `overwrite`."""
    out = Path(out)
    with out_lock(out):
        if out.exists() and not overwrite and ((out / MANIFEST).exists() or any(out.iterdir())):
            raise MocaError(f"{out}: already exists; choose another --out or pass --overwrite")
        tmp = temp_sibling(out)
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        try:
            yield tmp
            if out.exists():
                trash = temp_sibling(out, "old")
                os.replace(out, trash)
                os.replace(tmp, out)
                shutil.rmtree(trash, ignore_errors=True)
            else:
                os.replace(tmp, out)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise


@contextmanager
def publish(out: Path, kind: str, params: Any, inputs: list[dict], overwrite: bool = False,
            identity: Any = None) -> Iterator[Publication]:
    """Build an artifact in a temporary sibling and rename it into place, with its manifest, only if
    the block succeeds (`publish_dir`: locked for the whole run). `identity`: write_manifest's."""
    with publish_dir(out, overwrite) as tmp:
        pub = Publication(tmp, Path(out), kind, params, inputs)
        yield pub
        pub.manifest = write_manifest(tmp, kind, params, inputs, pub.stats, identity=identity)


def check_outputs(directory: Path, manifest: dict) -> str | None:
    """Why an artifact's files are not what its manifest recorded (`<file> <why>`), or None. Cheap:
    sizes, and HDF5 files opened with their datasets' recorded shapes; contents are not hashed."""
    for out in manifest.get("outputs", []):
        p = Path(directory) / out.get("path", "")
        if not p.is_file():
            return f"{out.get('path')} missing"
        size = p.stat().st_size
        if "bytes" in out and size != out["bytes"]:
            return f"{out['path']} is {size} bytes, the manifest recorded {out['bytes']}"
        if p.suffix in HDF5_SUFFIXES:
            try:
                shapes = _hdf5_shapes(p)
            except (OSError, KeyError, RuntimeError) as exc:
                return f"{out['path']} does not open as HDF5 ({str(exc).splitlines()[0]})"
            for name, shape in (out.get("shapes") or {}).items():
                if shapes.get(name) != shape:
                    return f"{out['path']} dataset '{name}' is {shapes.get(name)}, the manifest recorded {shape}"
    return None


def chain(directory: Path, _seen: set | None = None, depth: int = 0) -> list[dict]:
    """The artifact and its upstream artifacts, each with its freshness against what was recorded and
    whether its files are whole (`broken: <file> <why>`)."""
    seen = _seen if _seen is not None else set()
    directory = Path(directory)
    rows = []
    manifest = read_manifest(directory)
    problem = check_outputs(directory, manifest)
    rows.append({"depth": depth, "path": str(directory), "kind": manifest["kind"], "id": manifest["id"],
                 "role": None, "state": f"broken: {problem}" if problem else "complete",
                 "created": manifest.get("created")})
    for inp in manifest.get("inputs", []):
        p = Path(inp["path"])
        row = {"depth": depth + 1, "path": str(p), "role": inp["role"], "kind": inp.get("kind", "file"),
               "id": inp["id"], "created": None}
        rows.append(row)
        if not p.exists():
            row["state"] = "missing"
        elif inp["id"].startswith("sha256:"):
            try:
                row["state"] = "fresh" if "sha256:" + fingerprint(p) == inp["id"] else "stale (file changed)"
            except (MocaError, OSError) as exc:
                row["state"] = f"broken ({exc})"
        else:
            try:
                current = read_manifest(p)
            except MocaError as exc:
                row["state"] = f"broken ({exc})"
                continue
            if current["id"] != inp["id"]:
                row["state"] = "stale (upstream changed since this artifact was made)"
            elif str(p.resolve()) in seen:
                row["state"] = "fresh"
            else:
                seen.add(str(p.resolve()))
                rows.pop()
                sub = chain(p, seen, depth + 1)
                sub[0]["role"] = inp["role"]
                if not sub[0]["state"].startswith("broken"):
                    sub[0]["state"] = "fresh"
                rows.extend(sub)
    return rows


def check_made_from(artifact: Path, kind: str, upstream: Path, upstream_kind: str) -> tuple[dict, dict]:
    """Manifests of `artifact` and its `upstream`; refuses an artifact recorded from another upstream."""
    up = read_manifest(upstream, upstream_kind)
    down = read_manifest(artifact, kind)
    for inp in down.get("inputs", []):
        if inp.get("role") == upstream_kind and inp.get("id") != up["id"]:
            raise MocaError(f"{artifact}: made from another {upstream_kind} artifact than {upstream} "
                            f"(id {inp['id'][:12]} vs {up['id'][:12]}); rebuild it from {upstream}")
    return down, up
