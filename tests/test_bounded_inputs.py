"""Every reader of a user's JSON/YAML file refuses what would crash or hang it with one line (issue 23 item 3):
JSON nested 200,000 deep (RecursionError before), `/dev/zero` (MemoryError), a FIFO (a hang), a sparse file
claiming gigabytes."""

import json
import os
import signal
from contextlib import contextmanager

import pytest

from moca3d_cli.artifacts import read_manifest
from moca3d_cli.data.detections import read_detections
from moca3d_cli.data.omni3d import read_omni3d
from moca3d_cli.data.omni3d_predictions import read_omni3d_predictions
from moca3d_cli.data.predictions import read_predictions
from moca3d_cli.errors import MocaError
from moca3d_cli.stages.predict.settings import read_boxes_file
from moca3d_cli.stages.train import load_recipe


def _manifest(path):
    # an artifact folder whose manifest.json is the file under test
    folder = path.parent / "artifact"
    folder.mkdir(exist_ok=True)
    target = folder / "manifest.json"
    if target.exists() or target.is_symlink():
        target.unlink()
    target.symlink_to(path)
    return read_manifest(folder)


READERS = {
    "omni3d": (read_omni3d, "KITTI_train.json"),
    "jsonl predictions": (read_predictions, "preds.jsonl"),
    "omni3d predictions": (read_omni3d_predictions, "preds.json"),
    "detections": (read_detections, "dets.json"),
    "boxes": (read_boxes_file, "boxes.json"),
    "recipe": (load_recipe, "recipe.yaml"),
    "manifest": (_manifest, "m.json"),
}


@contextmanager
def _deadline(seconds: int):
    def expire(*_):
        raise TimeoutError(f"no answer in {seconds} s (a hang)")
    old = signal.signal(signal.SIGALRM, expire)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _refused(reader, path):
    with _deadline(20), pytest.raises(MocaError) as caught:
        reader(path)
    assert "\n" not in str(caught.value)
    return str(caught.value)


@pytest.mark.parametrize("name", READERS)
@pytest.mark.parametrize("text", ["[" * 200_000, '{"a":' * 200_000, "[" * 200_000 + "]" * 200_000])
def test_deep_nesting_is_one_line(tmp_path, name, text):
    reader, file_name = READERS[name]
    path = tmp_path / file_name
    path.write_text(text)
    _refused(reader, path)


@pytest.mark.parametrize("name", READERS)
def test_a_fifo_is_refused_without_blocking(tmp_path, name):
    reader, file_name = READERS[name]
    path = tmp_path / file_name
    os.mkfifo(path)
    _refused(reader, path)


@pytest.mark.parametrize("name", READERS)
def test_a_device_is_refused(tmp_path, name):
    reader, file_name = READERS[name]
    path = tmp_path / file_name
    path.symlink_to("/dev/zero")
    _refused(reader, path)


@pytest.mark.parametrize("name", [n for n in READERS if n not in ("jsonl predictions",)])
def test_a_sparse_file_claiming_gigabytes_is_not_read(tmp_path, name):
    reader, file_name = READERS[name]
    path = tmp_path / file_name
    with open(path, "wb") as f:
        f.truncate(9 << 30)          # 9 GiB of nothing: over every reader's bound
    assert "more than the" in _refused(reader, path)


def test_a_jsonl_line_longer_than_a_record_is_refused(tmp_path):
    path = tmp_path / "preds.jsonl"
    with open(path, "wb") as f:
        f.truncate(1 << 30)          # one 1 GiB "line" of NUL bytes
    assert "longer than" in _refused(read_predictions, path)


def test_a_small_file_reads_under_an_address_space_limit(tmp_path):
    """Batch schedulers set RLIMIT_AS (`ulimit -v 6000000`): reading a 124 KB JSON must not reserve the 8 GiB
    bound up front, nor a JSON-lines file its 16 MiB line bound."""
    import resource
    import subprocess
    import sys

    doc = tmp_path / "small.json"
    doc.write_text(json.dumps({"images": [{"id": i, "file_path": f"x/{i:06d}.jpg"} for i in range(3000)]}))
    lines = tmp_path / "small.jsonl"
    lines.write_text("".join(json.dumps({"id": i}) + "\n" for i in range(100)))
    script = ("import sys\nfrom moca3d_cli.bounded import iter_lines, read_json\n"
              "print(len(read_json(sys.argv[1], 'x')['images']), sum(1 for _ in iter_lines(sys.argv[2], 'y')))\n")

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (6_000_000 * 1024, 6_000_000 * 1024))

    done = subprocess.run([sys.executable, "-c", script, str(doc), str(lines)], capture_output=True, text=True,
                          preexec_fn=limit, timeout=120)
    assert done.returncode == 0 and done.stdout.split() == ["3000", "100"], done.stderr[-2000:]


@pytest.mark.parametrize("digits", [400, 5000])
def test_huge_integers_are_floats_in_files_and_refused_in_strict_json(digits):
    from moca3d_cli.bounded import JSONError, loads_json

    text = '{"id": 1%s, "v": [-1%s]}' % ("0" * (digits - 1), "0" * (digits - 1))
    got = loads_json(text.replace("}", ', "n": NaN}'))       # the Python-parser path (NaN) of a file
    assert got["id"] == float("inf") and got["v"] == [float("-inf")]
    with pytest.raises(JSONError, match="too large"):
        loads_json(text, allow_nan=False)
    assert loads_json('{"id": 123456789012345678901}') == {"id": 1.2345678901234568e20}
