"""cache-features checks its progress record against the store instead of trusting it, and one store has one
writer (issue 23 item 3): a record that claims rows the store does not hold, or does not parse, gives the
bytes of an uninterrupted run; a second `--resume` on a store being written stops with one line."""

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
from test_features import _KILLED_RUN, FP32, ROOT, _all, make_prepared

from moca3d_cli.artifacts import read_manifest
from moca3d_cli.data.features import FeatureReader
from moca3d_cli.errors import MocaError
from moca3d_cli.model.random_backbone import make_random_original_checkpoint
from moca3d_cli.stages.cache_features import run_cache_features

pytestmark = pytest.mark.usefixtures("one_thread")
SIZES = [(64 + 8 * i, 48 + 4 * i) for i in range(8)]


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    return make_random_original_checkpoint(tmp_path_factory.mktemp("ckpt") / "dinov3_tiny.pth", seed=3)


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory, tiny_ckpt):
    tmp = tmp_path_factory.mktemp("ref")
    prepared = make_prepared(tmp, SIZES)
    run_cache_features(prepared, tiny_ckpt, tmp / "features", FP32)
    return prepared, tmp / "features"


def _started_store(ref, out, computed: int, record: str):
    """A copy of a finished store put back to a started one: rows from `computed` on never written
    (zero, not valid), no manifest, and `record` as its progress record."""
    out.mkdir()
    with open(ref / "features.h5", "rb") as src, open(out / "features.h5", "wb") as dst:
        dst.write(src.read())
    with h5py.File(out / "features.h5", "r+") as f:
        f["features"][computed:] = 0
        f["valid"][computed:] = False
    (out / "features.progress.json").write_text(record)


@pytest.mark.parametrize("record", [
    json.dumps({"next": len(SIZES) + 35, "failed": {}}),     # `next` pushed past the end
    json.dumps({"next": len(SIZES), "failed": {}}),          # every row claimed, 3 of them written
    json.dumps({"next": 2, "failed": {"99": "x"}}),          # a failed row it never attempted
    '{"next": 3, "fai',                                      # truncated
    "[1, 2]",
    json.dumps({"next": "3", "failed": {}}),
])
def test_resume_recomputes_what_the_record_claims_but_the_store_lacks(reference_run, tiny_ckpt, tmp_path, record):
    prepared, ref = reference_run
    out = tmp_path / "features"
    _started_store(ref, out, 3, record)
    run_cache_features(prepared, tiny_ckpt, out, FP32, resume=True)
    stats = read_manifest(out, "features")["stats"]
    assert stats["bad_images"] == 0 and stats["computed"] >= len(SIZES) - 3
    assert _all(FeatureReader(out)).tobytes() == _all(FeatureReader(ref)).tobytes()


def test_a_trustworthy_record_still_skips_the_rows_it_holds(reference_run, tiny_ckpt, tmp_path):
    prepared, ref = reference_run
    out = tmp_path / "features"
    _started_store(ref, out, 3, json.dumps({"next": 3, "failed": {}}))
    run_cache_features(prepared, tiny_ckpt, out, FP32, resume=True)
    assert read_manifest(out, "features")["stats"]["computed"] == len(SIZES) - 3
    assert _all(FeatureReader(out)).tobytes() == _all(FeatureReader(ref)).tobytes()


def test_a_second_resume_on_a_store_being_written_is_one_line(tiny_ckpt, tmp_path):
    sizes = [(320 + 7 * i, 240 + 5 * i) for i in range(40)]
    prepared = make_prepared(tmp_path, sizes)
    out = tmp_path / "features"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_RUN, str(prepared), str(tiny_ckpt), str(out)], env=env)
    try:
        progress = out / "features.progress.json"
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None and not progress.exists():
            time.sleep(0.01)
        assert proc.poll() is None and not (out / "manifest.json").exists(), "the first run ended too soon"
        with pytest.raises(MocaError, match=rf"another moca3d run \(pid {proc.pid}\) is writing it"):
            run_cache_features(prepared, tiny_ckpt, out, FP32, resume=True)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    run_cache_features(prepared, tiny_ckpt, out, FP32, resume=True)   # the lock went with its holder
    valid = FeatureReader(out).valid
    assert np.asarray(valid).all()
