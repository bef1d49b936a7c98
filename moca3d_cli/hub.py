"""Model arguments that name a Hugging Face Hub repository instead of a local path.

`ORG/NAME` (a whole repository: a DINOv3 folder, or a repository holding one .safetensors checkpoint)
and `ORG/NAME:FILE` (one file of it) resolve through `huggingface_hub`'s own cache and rules:
`HF_HUB_CACHE` / `HF_HOME` for the cache, `HF_HUB_OFFLINE=1` for no network. The cache is tried
first, so a cached model never touches the network. An argument that exists on disk, or that looks
like a file path (`checkpoints/x.safetensors`), is a local path and is returned as given.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from .errors import MocaError

# Repository ids are `owner/name` of letters, digits, '-', '_', '.'; a file may follow after ':'.
_HUB_ID = re.compile(r"^(?P<repo>[A-Za-z0-9][\w.-]*/[\w.-]+)(?::(?P<file>[^:]+))?$")
# A last component with one of these endings is a file the user means on disk, not a repository name.
_FILE_SUFFIXES = (".pth", ".pt", ".safetensors", ".bin", ".ckpt", ".json")
# The weights a DINOv3 folder needs (`model/backbone.py` reads config.json + model.safetensors).
BACKBONE_FILES = ["config.json", "model.safetensors"]


def hub_id(spec: str | Path) -> tuple[str, str | None] | None:
    """(repo_id, file or None) when `spec` names a Hub repository rather than a local path, else None."""
    text = str(spec)
    if Path(text).exists():
        return None
    m = _HUB_ID.match(text)
    if m is None or (m["file"] is None and text.lower().endswith(_FILE_SUFFIXES)):
        return None
    if Path(text.split("/")[0]).is_dir():       # `runs/best`: a local folder that is missing a part
        return None
    _check_hub_id(text, m["repo"], m["file"])
    return m["repo"], m["file"]


def _check_hub_id(spec: str, repo: str, file: str | None) -> None:
    """The Hub's own rules for a repository id (no '..' or '--', no part starting or ending with '.' or '-'),
    and a file path that stays inside the repository, as one line before the library is asked."""
    bad_part = next((part for part in repo.split("/") if part in (".", "..") or ".." in part or "--" in part
                     or part[0] in ".-" or part[-1] in ".-" or len(part) > 96), None)
    if bad_part is not None:
        raise MocaError(f"'{spec}': not a local path, and '{repo}' is not a Hugging Face Hub repository id "
                        f"(ORG/NAME of letters, digits, '-', '_', '.'; no '..' or '--', no part starting or ending "
                        f"with '.' or '-')")
    if file is not None and (file.startswith("/") or ".." in Path(file).parts or "\\" in file or not file.strip()):
        raise MocaError(f"'{spec}': the file '{file}' after ':' must be a path inside the repository "
                        f"(no leading '/', no '..')")


def _offline() -> bool:
    from huggingface_hub import constants

    # Read at call time as well: the library reads it once at import.
    return constants.HF_HUB_OFFLINE or os.environ.get("HF_HUB_OFFLINE", "").upper() in ("1", "ON", "YES", "TRUE")


def _cache_dir() -> str | None:
    return os.environ.get("HF_HUB_CACHE") or None


def _fetch(repo: str, file: str | None, patterns: list[str] | None, what: str) -> Path:
    """The local path of `repo` (a snapshot folder) or of its `file`: from the cache, else downloaded."""
    from huggingface_hub import hf_hub_download, snapshot_download
    from huggingface_hub.errors import (
        EntryNotFoundError,
        GatedRepoError,
        HfHubHTTPError,
        LocalEntryNotFoundError,
        RepositoryNotFoundError,
    )
    from huggingface_hub.utils import logging as hf_logging

    def get(local_only: bool) -> Path:
        # The library logs each retry of an unreachable Hub; the one line below says what matters.
        before = hf_logging.get_verbosity()
        hf_logging.set_verbosity_error()
        try:
            if file is not None:
                return Path(hf_hub_download(repo, file, cache_dir=_cache_dir(), local_files_only=local_only))
            return Path(snapshot_download(repo, cache_dir=_cache_dir(), allow_patterns=patterns,
                                          local_files_only=local_only))
        finally:
            hf_logging.set_verbosity(before)

    spec = repo + (f":{file}" if file else "")
    command = f"hf download {repo}" + (f" {file}" if file else "")
    try:
        try:
            return get(local_only=True)
        except (LocalEntryNotFoundError, EntryNotFoundError, FileNotFoundError):
            if _offline():
                raise
            return get(local_only=False)
    except GatedRepoError:
        raise MocaError(f"{what} '{spec}': the Hub repository is gated; accept its licence on huggingface.co, "
                        f"then `hf auth login` and `{command}`") from None
    except RepositoryNotFoundError:
        raise MocaError(f"{what} '{spec}': no such Hugging Face Hub repository (or it is private; "
                        f"`hf auth login`), and no local path of that name") from None
    except (LocalEntryNotFoundError, EntryNotFoundError, FileNotFoundError, HfHubHTTPError, OSError) as exc:
        where = "HF_HUB_OFFLINE is set" if _offline() else "the Hub cannot be reached"
        if isinstance(exc, EntryNotFoundError) and not isinstance(exc, LocalEntryNotFoundError):
            where = f"the repository has no file '{file}'"
        raise MocaError(f"{what} '{spec}': no local path of that name, not in the Hugging Face cache "
                        f"({_cache_dir() or 'default HF_HUB_CACHE'}) and {where}; download it where there is "
                        f"network with `{command}` (then copy the cache, or set HF_HUB_CACHE)") from None


def resolve_backbone(spec: str | Path) -> Path:
    """A DINOv3 argument -> a local path: as given, or the Hub snapshot folder / file it names."""
    ids = hub_id(spec)
    if ids is None:
        return Path(spec)
    repo, file = ids
    return _fetch(repo, file, None if file else BACKBONE_FILES, "backbone")


def resolve_checkpoint(spec: str | Path) -> Path:
    """A MoCA3D checkpoint argument -> a local file: as given, or the Hub file it names.

    `ORG/NAME` without a file means the repository's only `.safetensors` file.
    """
    ids = hub_id(spec)
    if ids is None:
        return Path(spec)
    repo, file = ids
    if file is not None:
        return _fetch(repo, file, None, "checkpoint")
    folder = _fetch(repo, None, ["*.safetensors"], "checkpoint")
    found = sorted(folder.glob("*.safetensors"))
    if len(found) != 1:
        names = ", ".join(p.name for p in found) or "none"
        raise MocaError(f"checkpoint '{spec}': the repository holds {len(found)} .safetensors files ({names}); "
                        f"name one as {repo}:FILE")
    return found[0]
