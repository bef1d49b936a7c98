"""Reading what a user hands over without trusting what it claims: regular files only, bounded sizes and
bounded nesting.

A FIFO would block the reader forever, a device (`/dev/zero`) never ends, a sparse file claims gigabytes it
does not hold, and JSON nested 200,000 deep exhausts the parser's recursion. Every reader of a user's JSON,
JSON lines or YAML file opens it through `open_regular` / `read_bytes` and parses through `loads_json` /
`loads_yaml`, so each of those is one `MocaError` line naming the file.
"""

from __future__ import annotations

import json
import os
import reprlib
import stat
from pathlib import Path
from typing import IO, Any, Iterator

import orjson

from .errors import MocaError

GiB = 1 << 30
MiB = 1 << 20
# Several times Omni3D's largest annotation file; a JSON document above this is refused before reading.
MAX_JSON_BYTES = 8 * GiB
# Recipes, manifests, progress records: a few KB; a megabyte-sized one is not ours.
MAX_SMALL_BYTES = 64 * MiB
# One record of a JSON-lines file (a prediction, a predict record).
MAX_LINE_BYTES = 16 * MiB
# orjson's own limit (its documents nest at most 1024 deep); Omni3D's nest 5 deep.
MAX_DEPTH = 1024
# Integers longer than this are read as floats, as orjson does: a 64-bit integer has at most 20 digits, and
# Python's parser would turn 400 digits into an int no float or int64 holds (OverflowError later) and 5,000
# into a ValueError.
MAX_INT_DIGITS = 20
# Reads grow their buffer this much at a time, so the bound is never allocated up front (under RLIMIT_AS).
READ_CHUNK_BYTES = 16 * MiB
# PyYAML composes a node in two Python frames per level, so YAML stays far below the recursion limit;
# recipes nest 3 deep.
MAX_YAML_DEPTH = 64


_SHORT = reprlib.Repr()
_SHORT.maxlevel, _SHORT.maxlist, _SHORT.maxdict, _SHORT.maxstring, _SHORT.maxother, _SHORT.maxlong = 3, 8, 6, 40, 40, 40


def short(value: Any, limit: int = 60) -> str:
    """A value for an error message, at most `limit` characters, however deep or long it is (repr and
    json.dumps recurse per level and would raise RecursionError on a document nested 1000 deep)."""
    text = _SHORT.repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def _size_text(n: int) -> str:
    return f"{n / GiB:.1f} GiB" if n >= GiB else f"{n / MiB:.1f} MiB" if n >= MiB else f"{n} bytes"


def open_regular(path: Path | str, what: str, max_bytes: int | None = None) -> IO[bytes]:
    """`open(path, "rb")` for a regular file of at most `max_bytes`; MocaError for anything else.

    Opened non-blocking, so a FIFO put in the file's place returns at once and is refused by its type."""
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        raise MocaError(f"{path}: {what} not found") from None
    except OSError as exc:
        raise MocaError(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = ("a folder" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode)
                    else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else "not a file")
            raise MocaError(f"{path}: {what} must be a regular file, this is {kind}")
        if max_bytes is not None and st.st_size > max_bytes:
            raise MocaError(f"{path}: {what} is {_size_text(st.st_size)}, more than the {_size_text(max_bytes)} "
                            f"such a file can be; not read")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_bytes(path: Path | str, what: str, max_bytes: int = MAX_JSON_BYTES) -> bytes:
    """The whole of a regular file of at most `max_bytes`."""
    with open_regular(path, what, max_bytes) as f:
        try:
            return read_at_most(f, max_bytes)
        except OSError as exc:
            raise MocaError(f"{path}: cannot read {what} ({exc.strerror or exc})") from None


def read_at_most(f: IO[bytes], max_bytes: int) -> bytes:
    """At most `max_bytes` of `f`, read in chunks: `f.read(max_bytes + 1)` would reserve the whole bound
    first (gigabytes for a small file), which a process under `ulimit -v` cannot."""
    parts, left = [], max_bytes
    while left > 0:
        block = f.read(min(READ_CHUNK_BYTES, left))
        if not block:
            break
        parts.append(block)
        left -= len(block)
    return b"".join(parts)


def read_text(path: Path | str, what: str, max_bytes: int = MAX_SMALL_BYTES) -> str:
    raw = read_bytes(path, what, max_bytes)
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise MocaError(f"{path}: {what} is not UTF-8 text") from None


def iter_lines(path: Path | str, what: str, max_line_bytes: int = MAX_LINE_BYTES) -> Iterator[tuple[int, bytes]]:
    """(line number from 1, line) of a regular file, each line at most `max_line_bytes` (a file of any size)."""
    with open_regular(path, what) as f:
        for n, line in enumerate(iter(lambda: f.readline(max_line_bytes + 1), b""), start=1):
            if len(line) > max_line_bytes:
                raise MocaError(f"{path}: line {n} of {what} is longer than {_size_text(max_line_bytes)}; "
                                f"not a file of records")
            yield n, line


class JSONError(ValueError):
    """`loads_json` could not parse: `msg`, and `lineno` / `colno` where the standard parser tells them."""

    def __init__(self, msg: str, lineno: int | None = None, colno: int | None = None):
        super().__init__(msg)
        self.msg, self.lineno, self.colno = msg, lineno, colno

    @property
    def where(self) -> str:
        return f" at line {self.lineno} column {self.colno}" if self.lineno is not None else ""


def _int_or_float(text: str) -> int | float:
    """An integer literal as orjson reads it: an int up to MAX_INT_DIGITS digits, else a float (inf past
    a float's range), which every later finiteness check sees."""
    return int(text) if len(text.lstrip("-")) <= MAX_INT_DIGITS else float(text)


def loads_json(raw: bytes | str, allow_nan: bool = True) -> Any:
    """JSON text -> Python objects, nested at most MAX_DEPTH deep, integers of at most MAX_INT_DIGITS digits
    (longer ones become floats; with `allow_nan=False` a number past a float's range is refused); JSONError
    (never RecursionError, OverflowError or ValueError) otherwise. The one JSON reader of the CLI and the service.

    orjson reads it when it can (fast, and bounded to 1024 levels); Python's parser, which also reads the
    NaN / Infinity that Python's json writes, takes only what orjson refused for those."""
    try:
        return orjson.loads(raw)
    except orjson.JSONDecodeError as exc:
        if "depth limit" in str(exc) or "recursion" in str(exc).lower():
            raise JSONError(f"nested deeper than {MAX_DEPTH} levels") from None
        if "infinity when parsed" in str(exc) and not allow_nan:
            raise JSONError("a number too large for a float", exc.lineno, exc.colno) from None
        first = exc
    if not allow_nan:
        raise JSONError(first.msg, first.lineno, first.colno) from None
    try:
        return json.loads(raw, parse_int=_int_or_float)
    except json.JSONDecodeError as exc:
        raise JSONError(exc.msg, exc.lineno, exc.colno) from None
    except UnicodeDecodeError:
        raise JSONError("not UTF-8 text") from None
    except RecursionError:  # unreachable after orjson's check, kept so no input can turn into a traceback
        raise JSONError(f"nested deeper than {MAX_DEPTH} levels") from None


def read_json(path: Path | str, what: str, max_bytes: int = MAX_JSON_BYTES, allow_nan: bool = True) -> Any:
    """A regular JSON file of at most `max_bytes`, parsed (`loads_json`); one MocaError line for any fault."""
    raw = read_bytes(path, what, max_bytes)
    try:
        return loads_json(raw, allow_nan)
    except JSONError as exc:
        raise MocaError(f"{path}: {what} is not valid JSON ({exc.msg}{exc.where})") from None


def loads_yaml(text: str) -> Any:
    """YAML (safe tags only) nested at most MAX_YAML_DEPTH deep; yaml.YAMLError otherwise (PyYAML's composer
    recurses per level, so a deeper document is refused here, before it reaches it)."""
    import yaml

    depth, deepest = 0, 0
    for token in yaml.scan(text, Loader=yaml.SafeLoader):
        if isinstance(token, (yaml.BlockMappingStartToken, yaml.BlockSequenceStartToken,
                              yaml.FlowMappingStartToken, yaml.FlowSequenceStartToken)):
            depth += 1
            deepest = max(deepest, depth)
            if deepest > MAX_YAML_DEPTH:
                raise yaml.YAMLError(f"nested deeper than {MAX_YAML_DEPTH} levels")
        elif isinstance(token, (yaml.BlockEndToken, yaml.FlowMappingEndToken, yaml.FlowSequenceEndToken)):
            depth -= 1
    return yaml.safe_load(text)
