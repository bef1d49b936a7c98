"""Artifact directories: manifest written last, content id, atomic publish, input checks, status.

Every stage writes one directory. `manifest.json` is written last (itself atomically), so a
directory without it is incomplete. Short stages build the whole directory in a temporary sibling
and rename it into place (`publish`); long, resumable stages (features, train) write in place and
call `write_manifest` when they finish.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import shutil
import subprocess
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

from . import __version__
from .config import to_dict
from .errors import MocaError

MANIFEST = "manifest.json"
KINDS = ("prepared", "features", "train", "eval", "predict")
SCHEMAS = {"prepared": 1, "features": 1, "train": 1, "eval": 1, "predict": 1, "boxes": 1}


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def cached_sha256(path: Path) -> str:
    """sha256 of a large file (a checkpoint), cached in `<file>.sha256` keyed by size and mtime."""
    path = Path(path)
    st = path.stat()
    key = f"{st.st_size}:{st.st_mtime_ns}"
    side = path.with_name(path.name + ".sha256")
    try:
        stored_key, digest = side.read_text().split()
        if stored_key == key:
            return digest
    except (OSError, ValueError):
        pass
    digest = sha256_file(path)
    try:
        side.write_text(f"{key} {digest}\n")
    except OSError:
        pass  # read-only location: recompute next time
    return digest


def artifact_id(kind: str, schema: int, params: Any, inputs: list[dict]) -> str:
    body = {"kind": kind, "schema": schema, "params": to_dict(params),
            "inputs": sorted((i["role"], i["id"]) for i in inputs)}
    return hashlib.sha256(canonical_json(body).encode()).hexdigest()


def _git_revision() -> str | None:
    try:
        here = Path(__file__).resolve().parent
        out = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        if out.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None


def environment() -> dict:
    """Versions of what produced an artifact (read from package metadata: importing torch costs ~1 s)."""
    import sys
    from importlib import metadata

    env = {"python": platform.python_version(), "platform": platform.platform()}
    for dist in ("torch", "numpy", "h5py", "transformers"):
        try:
            env[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            pass
    torch = sys.modules.get("torch")  # only a stage that already uses torch can have touched CUDA
    if torch is not None and torch.cuda.is_available():
        env["cuda"] = torch.version.cuda
        env["gpu"] = torch.cuda.get_device_name(0)
    return env


def fingerprint(path: Path) -> str:
    """sha256 of a plain input: a file, or a folder that is not an artifact (a Hugging Face model
    folder is identified by its `model.safetensors`; any other folder by all of its files)."""
    path = Path(path)
    if path.is_file():
        return cached_sha256(path)
    weights = path / "model.safetensors"
    if weights.is_file():
        return cached_sha256(weights)
    h = hashlib.sha256()
    for p in sorted(q for q in path.rglob("*") if q.is_file() and not q.name.endswith(".sha256")):
        h.update(f"{p.relative_to(path)}:{cached_sha256(p)}\n".encode())
    return h.hexdigest()


def input_ref(role: str, path: Path, kind: str | None = None) -> dict:
    """Reference to an input: an artifact directory by its manifest id, anything else by its sha256."""
    path = Path(path)
    if not path.exists():
        raise MocaError(f"{path}: not found (input '{role}')")
    if kind is not None or (path / MANIFEST).is_file():
        manifest = read_manifest(path, kind)
        return {"role": role, "path": str(path.resolve()), "id": manifest["id"], "kind": manifest["kind"]}
    return {"role": role, "path": str(path.resolve()), "id": "sha256:" + fingerprint(path)}


def read_manifest(directory: Path, kind: str | None = None) -> dict:
    """The manifest of a complete artifact; a missing/incomplete/wrong-kind artifact is a MocaError."""
    directory = Path(directory)
    path = directory / MANIFEST
    if not directory.exists():
        raise MocaError(f"{directory}: no such artifact directory")
    if not path.is_file():
        raise MocaError(f"{directory}: incomplete artifact (no {MANIFEST}); rerun the stage that makes it"
                        + (" or use --resume" if kind in ("features", "train") else ""))
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise MocaError(f"{path}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(manifest, dict) or "kind" not in manifest or "id" not in manifest:
        raise MocaError(f"{path}: not a moca3d manifest (fields 'kind' and 'id' missing)")
    if kind is not None and manifest["kind"] != kind:
        raise MocaError(f"{directory}: is a '{manifest['kind']}' artifact, expected '{kind}'")
    expected = SCHEMAS.get(manifest["kind"])
    if expected is not None and manifest.get("schema") != expected:
        raise MocaError(f"{path}: field 'schema' is {manifest.get('schema')}, this moca3d reads {expected}; "
                        f"rebuild the artifact with this version")
    return manifest


def _outputs(directory: Path, hash_limit_bytes: int) -> list[dict]:
    out = []
    for p in sorted(directory.rglob("*")):
        if p.is_file() and p.name != MANIFEST:
            size = p.stat().st_size
            entry = {"path": str(p.relative_to(directory)), "bytes": size}
            if size <= hash_limit_bytes:
                entry["sha256"] = sha256_file(p)
            out.append(entry)
    return out


def write_manifest(directory: Path, kind: str, params: Any, inputs: list[dict], stats: dict | None = None,
                   hash_limit_bytes: int = 1 << 30, extra: dict | None = None) -> dict:
    """Write `manifest.json` (atomically, last). Outputs larger than `hash_limit_bytes` get size only."""
    directory = Path(directory)
    schema = SCHEMAS[kind]
    manifest = {
        "kind": kind,
        "schema": schema,
        "id": artifact_id(kind, schema, params, inputs),
        "params": to_dict(params),
        "inputs": inputs,
        "outputs": _outputs(directory, hash_limit_bytes),
        "code": {"version": __version__, "git": _git_revision()},
        "env": environment(),
        "stats": stats or {},
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    if extra:
        manifest.update(extra)
    tmp = directory / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=2, default=str) + "\n")
    os.replace(tmp, directory / MANIFEST)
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
def publish(out: Path, kind: str, params: Any, inputs: list[dict], overwrite: bool = False) -> Iterator[Publication]:
    """Build an artifact in a temporary sibling and rename it into place only if the block succeeds."""
    out = Path(out)
    if out.exists() and not overwrite:
        if (out / MANIFEST).exists() or any(out.iterdir()):
            raise MocaError(f"{out}: already exists; choose another --out or pass --overwrite")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    pub = Publication(tmp, out, kind, params, inputs)
    try:
        yield pub
        pub.manifest = write_manifest(tmp, kind, params, inputs, pub.stats)
        if out.exists():
            trash = out.parent / f".{out.name}.old-{os.getpid()}"
            os.replace(out, trash)
            os.replace(tmp, out)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def chain(directory: Path, _seen: set | None = None, depth: int = 0) -> list[dict]:
    """The artifact and its upstream artifacts, each with its freshness against what was recorded."""
    seen = _seen if _seen is not None else set()
    directory = Path(directory)
    rows = []
    manifest = read_manifest(directory)
    rows.append({"depth": depth, "path": str(directory), "kind": manifest["kind"], "id": manifest["id"],
                 "role": None, "state": "complete", "created": manifest.get("created")})
    for inp in manifest.get("inputs", []):
        p = Path(inp["path"])
        row = {"depth": depth + 1, "path": str(p), "role": inp["role"], "kind": inp.get("kind", "file"),
               "id": inp["id"], "created": None}
        rows.append(row)
        if not p.exists():
            row["state"] = "missing"
        elif inp["id"].startswith("sha256:"):
            row["state"] = "fresh" if "sha256:" + fingerprint(p) == inp["id"] else "stale (file changed)"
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
                sub[0]["role"], sub[0]["state"] = inp["role"], "fresh"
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


def check_fresh(directory: Path, recorded: dict) -> None:
    """Refuse an upstream artifact whose id differs from what a downstream artifact recorded."""
    current = read_manifest(directory)
    if current["id"] != recorded["id"]:
        raise MocaError(f"{directory}: stale — its id changed since '{recorded['role']}' was recorded "
                        f"({recorded['id'][:12]} -> {current['id'][:12]}); rebuild the downstream artifact")
