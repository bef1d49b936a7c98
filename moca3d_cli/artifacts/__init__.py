"""What a stage writes and how: `writers` (every file, whole or not at all, and the one JSON encoder),
`locks` (the lock on an `--out`, process liveness), `provenance` (checksums, git revision, library
versions), `manifest` (manifests, content ids, publishing, the chain of inputs).

The names below are the ones most stages and tests use; the rest are imported from their modules.
"""

from .locks import LOCK_SUFFIX, out_lock
from .manifest import MANIFEST, chain, check_made_from, fingerprint, input_ref, publish, read_manifest, write_manifest
from .provenance import cached_sha256, sha256_file
from .writers import atomic_path, atomic_write, filesystem_error, write_atomic, write_csv

__all__ = ["LOCK_SUFFIX", "MANIFEST", "atomic_path", "atomic_write", "cached_sha256", "chain", "check_made_from",
           "filesystem_error", "fingerprint", "input_ref", "out_lock", "publish", "read_manifest", "sha256_file",
           "write_atomic", "write_csv", "write_manifest"]
