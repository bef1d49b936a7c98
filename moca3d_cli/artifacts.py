"""Artifact directories: manifest written last, content id, atomic publish, input checks, status.

Every stage writes one directory. `manifest.json` is written last (itself atomically), so a
directory without it is incomplete. Short stages build the whole directory in a temporary sibling
and rename it into place (`publish`); long, resumable stages (features, train) write in place and
call `write_manifest` when they finish.

While a stage writes `--out` it holds an exclusive lock on `<out>.lock` beside it (`out_lock`;
`publish` takes it), so a second run on the same `--out` stops at once, naming the first one's pid.
Files are written through `atomic_write` / `atomic_path` (a temporary sibling, fsync, rename), and
`write_csv` is the one CSV writer.
"""

from __future__ import annotations

import csv
import errno
import fcntl
import hashlib
import json
import os
import platform
import re
import shutil
import subprocess
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import IO, Any, Iterable, Iterator, Sequence

from . import __version__
from .bounded import MAX_SMALL_BYTES, read_json
from .errors import MocaError
from .recipe_loader import to_dict

MANIFEST = "manifest.json"
LOCK_SUFFIX = ".lock"
SCHEMAS = {"prepared": 1, "features": 1, "train": 1, "eval": 1, "predict": 1, "boxes": 1}


def _temp_sibling(path: Path) -> Path:
    # hidden and named after the pid, so a crashed writer's leftovers are recognisable (and removable)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """A temporary sibling path for a writer that takes a file name (h5py, cv2, safetensors, savefig);
    on success it is fsynced and renamed onto `path`, on failure removed. Readers never see a half file."""
    path = Path(path)
    tmp = _temp_sibling(path)
    try:
        yield tmp
        _fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@contextmanager
def atomic_write(path: Path, mode: str = "wb", **open_kwargs) -> Iterator[IO]:
    """`open(path, mode)` that replaces `path` only when the block succeeds (temporary sibling, fsync, rename)."""
    with atomic_path(path) as tmp, open(tmp, mode, **open_kwargs) as f:
        yield f


def write_atomic(path: Path, data: bytes | str) -> Path:
    """Replace `path` with `data` atomically (text is written as UTF-8)."""
    with atomic_write(path, "w" if isinstance(data, str) else "wb",
                      **({"encoding": "utf-8"} if isinstance(data, str) else {})) as f:
        f.write(data)
    return Path(path)


def write_json_atomic(path: Path, data: Any) -> Path:
    """`data` as indented JSON, atomically."""
    return write_atomic(path, json.dumps(data, indent=1) + "\n")


def write_csv(path: Path, columns: Sequence[str], rows: Iterable[Sequence[Any] | dict]) -> Path:
    """One CSV table, atomically: a header of `columns`, then each row (a sequence in column order or
    a dict keyed by column; missing dict keys are empty cells)."""
    with atomic_write(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(columns)
        for row in rows:
            writer.writerow([row.get(c, "") for c in columns] if isinstance(row, dict) else row)
    return Path(path)


_PROC = Path("/proc/self/stat").exists()


def process_start(pid: int) -> str | None:
    """The kernel's start time of `pid` (Linux /proc): None when it is gone or a zombie.

    The start time tells a reused pid from the process it was.
    """
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return None if fields[0] in ("Z", "X") else fields[19]


def pid_alive(pid: int, start: str | None = None) -> bool:
    """Whether process `pid` runs (with `start`, from `process_start`: and is still that process). The one
    liveness check: temp-file owners, locks and DataLoader workers' parents are all asked this way."""
    if _PROC:
        now = process_start(pid)
        return now is not None and (start is None or now == start)
    try:  # no /proc (macOS): signal 0 only tells whether the pid exists
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's live process
    return True


def remove_stale_temps(out: Path) -> list[Path]:
    """Remove `.NAME.tmp-PID` / `.NAME.old-PID` siblings of `out` left by runs whose PID is dead."""
    out = Path(out)
    if not out.parent.is_dir():
        return []
    pattern = re.compile(rf"\.{re.escape(out.name)}\.(tmp|old)-(\d+)(\..*)?")
    removed = []
    for p in out.parent.iterdir():
        m = pattern.fullmatch(p.name)
        if m and int(m.group(2)) != os.getpid() and not pid_alive(int(m.group(2))):
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() and not p.is_symlink() else p.unlink(missing_ok=True)
            removed.append(p)
    return removed


_held_locks: dict[Path, int] = {}


def check_out_path(out: Path) -> None:
    """Refuse an `--out` that a stage cannot make its folder at: an existing file, or a symlink (publishing
    renames the folder into place, which would replace the link itself, not write where it points)."""
    out = Path(out)
    if out.is_symlink():
        raise MocaError(f"{out}: --out is a symbolic link (to {os.readlink(out)}); give the folder it points to "
                        f"or another --out")
    if out.exists() and not out.is_dir():
        raise MocaError(f"{out}: --out exists and is not a folder; choose another --out")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise MocaError(f"{out}: {parent} is not a folder; choose another --out")
            break


# What a full or read-only disk, or a folder the user may not write, raises from any writer.
_FILESYSTEM_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG,
                      errno.ENOTDIR, errno.EISDIR, errno.EEXIST, errno.ENAMETOOLONG, errno.EIO, errno.EBUSY}


def filesystem_error(exc: BaseException) -> str | None:
    """One line for a filesystem fault (`<file>: <why>`), or None when `exc` is not one. The atomic writers
    have already removed their temporary files, so what was there before is what remains."""
    if not isinstance(exc, OSError) or exc.errno not in _FILESYSTEM_ERRNOS:
        return None
    name = exc.filename or "a file"
    advice = {errno.ENOSPC: "free some space and rerun (a long stage continues with --resume)",
              errno.EDQUOT: "free some space and rerun (a long stage continues with --resume)",
              errno.EROFS: "choose an --out on a writable disk"}.get(exc.errno, "check the path and its permissions")
    return f"{name}: cannot write ({exc.strerror or os.strerror(exc.errno)}); {advice}"


@contextmanager
def out_lock(out: Path) -> Iterator[Path]:
    """Hold an exclusive lock on `<out>.lock` (beside `out`: the folder itself may be renamed into place)
    for the block; a second holder fails at once with the first one's pid. Re-entrant within a process.
    Taken, it also removes the temporary folders of dead earlier runs on `out`."""
    out = Path(out)
    lock = out.with_name(out.name + LOCK_SUFFIX)
    key = lock.resolve()
    if key in _held_locks:
        yield lock
        return
    check_out_path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as exc:
        raise MocaError(f"{out}: cannot write here ({exc.strerror or exc}: {exc.filename or lock}); "
                        f"choose another --out") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        if exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise
        raise MocaError(f"{out}: another moca3d run (pid {holder}) is writing it (lock {lock}); "
                        f"wait for it to finish or choose another --out") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _held_locks[key] = fd
    try:
        remove_stale_temps(out)
        yield lock
    finally:
        del _held_locks[key]
        os.ftruncate(fd, 0)  # the file stays (removing it would race with a waiting run); the pid goes
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def shipped_file(weights: Path, report: Path, missing: str) -> tuple[Path, dict]:
    """A file the package ships and its report, after checking the file's sha256 against the report's;
    `missing` says what the user can do when either is gone."""
    for path in (weights, report):
        if not path.is_file():
            raise MocaError(f"{path}: {missing}")
    info = json.loads(report.read_text())
    digest = sha256_file(weights)
    if digest != info.get("sha256"):
        raise MocaError(f"{weights}: sha256 {digest} is not the {info.get('sha256')} that {report.name} records "
                        f"(a changed file)")
    return weights, info


def checksum_cache_dir() -> Path:
    """Where checksums of large inputs are cached: `$XDG_CACHE_HOME/moca3d/sha256` (default ~/.cache), never
    beside the inputs themselves (users' dataset folders and Hub caches are not ours to write in)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "moca3d" / "sha256"


def cached_sha256(path: Path) -> str:
    """sha256 of a large file (a checkpoint), cached in the checksum cache keyed by its resolved path,
    device, inode, size and mtime (a file replaced or touched is hashed again)."""
    path = Path(path)
    real = os.path.realpath(path)
    st = os.stat(real)
    key = f"{real}\0{st.st_dev}:{st.st_ino}:{st.st_size}:{st.st_mtime_ns}"
    entry = checksum_cache_dir() / hashlib.sha256(real.encode(errors="surrogateescape")).hexdigest()
    try:
        stored_key, digest = entry.read_text(encoding="utf-8", errors="surrogateescape").rsplit("\n", 2)[:2]
        if stored_key == key and re.fullmatch(r"[0-9a-f]{64}", digest):
            return digest
    except (OSError, ValueError):
        pass
    digest = sha256_file(path)
    try:
        entry.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(entry, "w", encoding="utf-8", errors="surrogateescape") as f:
            f.write(f"{key}\n{digest}\n")
    except OSError:
        pass  # no writable cache folder: recompute next time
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
        "code": {"version": __version__, "git": _git_revision()},
        "env": environment(),
        "stats": stats or {},
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }
    if extra:
        manifest.update(extra)
    write_atomic(directory / MANIFEST, json.dumps(manifest, indent=2, default=str) + "\n")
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
        tmp = _temp_sibling(out)
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        try:
            yield tmp
            if out.exists():
                trash = out.with_name(f".{out.name}.old-{os.getpid()}")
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
