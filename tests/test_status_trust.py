"""`moca3d status` and every manifest reader check a manifest before using it, and print users' paths as text
(issue 23 items 3 and 4): wrongly typed fields and output paths outside the artifact are one line, a path
holding Rich markup is shown as it is, and a folder that cannot be an artifact is not advised `--overwrite`."""

import json
from pathlib import Path

import pytest

from moca3d_cli.artifacts import publish, read_manifest
from moca3d_cli.cli import main
from moca3d_cli.console import console


def make(path: Path) -> Path:
    with publish(path, "prepared", {"x": 1}, []) as pub:
        (pub.path / "f.txt").write_text("hi")
    return path


def _edit(art: Path, **fields) -> Path:
    manifest = json.loads((art / "manifest.json").read_text())
    manifest.update(fields)
    (art / "manifest.json").write_text(json.dumps(manifest))
    return art


@pytest.mark.parametrize("fields, needle", [
    ({"kind": []}, "field 'kind' must be a string"),
    ({"id": 5}, "field 'id' must be a string"),
    ({"inputs": 5}, "field 'inputs' must be a list"),
    ({"inputs": [{"role": "x", "path": 5, "id": "y"}]}, "inputs[0] field 'path' must be a string"),
    ({"outputs": {"a": 1}}, "field 'outputs' must be a list"),
    ({"outputs": [{"path": "/etc/shadow", "bytes": 1}]}, "is not a relative path inside the artifact"),
    ({"outputs": [{"path": "../../../etc/shadow"}]}, "is not a relative path inside the artifact"),
    ({"outputs": [{"path": "f.txt", "bytes": "2"}]}, "field 'bytes' must be a non-negative integer"),
    ({"outputs": [{"path": "f.txt", "shapes": [1]}]}, "field 'shapes' must map"),
])
def test_a_wrongly_typed_manifest_is_one_line(tmp_path, capsys, fields, needle):
    art = _edit(make(tmp_path / "a"), **fields)
    assert main(["status", str(art)]) == 1
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and str(art / "manifest.json") in err[0], err
    assert "shadow" not in captured.out


@pytest.mark.parametrize("text", ["[" * 200_000, "{" * 5000, '{"kind": "prepared", "id": "x"' + "]" * 10])
def test_a_deeply_nested_or_broken_manifest_is_one_line(tmp_path, capsys, text):
    art = make(tmp_path / "a")
    (art / "manifest.json").write_text(text)
    assert main(["status", str(art)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not valid JSON" in err[0], err


def test_a_path_with_rich_markup_is_printed_as_it_is(tmp_path, capsys):
    art = make(tmp_path / "run [/x] [bold]name[/bold]")
    old_width = console.width
    console.width = 400       # one line per row, so the path can be found whole
    try:
        assert main(["status", str(art)]) == 0
    finally:
        console.width = old_width
    assert str(art) in capsys.readouterr().out


def test_status_of_the_filesystem_root_does_not_advise_overwriting_it(capsys):
    assert main(["status", "/"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a moca3d artifact" in err[0] and "--overwrite" not in err[0], err


def test_a_manifest_that_is_a_fifo_or_too_big_is_one_line(tmp_path, capsys):
    import os

    art = make(tmp_path / "a")
    (art / "manifest.json").unlink()
    os.mkfifo(art / "manifest.json")
    # is_file() is false for a FIFO: the folder reads as incomplete, and nothing blocks on it
    assert main(["status", str(art)]) == 1
    assert "incomplete" in capsys.readouterr().err
    big = make(tmp_path / "b")
    with open(big / "manifest.json", "r+b") as f:
        f.truncate(200 << 20)      # sparse: claims 200 MB
    with pytest.raises(Exception, match="more than the 64.0 MiB"):
        read_manifest(big)
