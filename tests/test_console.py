"""Logs that read well in a file: no wrapping off a terminal, rates only over work done, the --resume
command on Ctrl-C for the stages that resume, `status` paths whole."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from moca3d_cli import console
from moca3d_cli.artifacts import write_manifest
from moca3d_cli.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_a_long_log_line_is_not_wrapped_off_a_terminal():
    """Rich folded a summary at 80 columns, cutting a file name in two ("broken.jp\\ng"): grep missed it."""
    name = "/tmp/" + "a-rather-long-folder-name/" * 6 + "broken.jpg"
    code = ("from moca3d_cli.console import log\n"
            f"log('predict: skipped {name}: not a decodable image (corrupt or unsupported format)')\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True,
                          env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin", "COLUMNS": "80"})
    assert done.stdout.count("\n") == 1 and name in done.stdout, done.stdout


def test_the_rate_counts_work_only(capsys, monkeypatch):
    """A run that skipped every picture (no boxes) said "34264.2 images/s"."""
    monkeypatch.setitem(console._state, "quiet", False)
    with console.progress_bar(3, "predict", "images", log_every_s=0.0) as bar:
        for _ in range(3):
            bar.advance(1, worked=0)
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-1] == "predict: 3/3 images" and not any("/s" in line for line in lines), lines
    with console.progress_bar(2, "predict", "images", log_every_s=0.0) as bar:
        bar.advance(1)
        bar.advance(1, worked=0)
    assert "images/s" in capsys.readouterr().out and 0 < bar.rate


@pytest.mark.parametrize("command,module,function", [
    (["cache-features", "--prepared", "p", "--backbone", "b.pth", "--out", "f"], "moca3d_cli.stages.cache_features",
     "run_cache_features_command"),
    (["train", "--prepared", "p", "--features", "f", "--out", "r"], "moca3d_cli.stages.train", "run_train_command"),
    (["predict", "pics/", "--detections", "d.json", "--checkpoint", "c", "--backbone", "b", "--out", "o"],
     "moca3d_cli.stages.predict.single",
     "run_predict_command"),
])
def test_ctrl_c_in_a_resumable_stage_says_how_to_continue(command, module, function, monkeypatch, capsys):
    import importlib

    def interrupt(*_args, **_kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(importlib.import_module(module), function, interrupt)
    assert main(command) == 130
    err = capsys.readouterr().err.strip()
    assert err.startswith("interrupted; continue where it stopped") and err.endswith(
        "moca3d " + " ".join(command) + " --resume"), err


def test_every_command_with_resume_names_it_on_ctrl_c():
    # a command that takes --resume and is not in RESUMABLE would say only "interrupted"
    import inspect

    from moca3d_cli.cli import app

    with_resume = {c.name or c.callback.__name__.replace("_", "-") for c in app.registered_commands
                   if "resume" in inspect.signature(c.callback).parameters}
    assert with_resume == set(console.RESUMABLE)


def test_ctrl_c_elsewhere_is_one_word():
    assert console.interrupted(["eval", "--predictions", "x"]) == "interrupted"
    assert console.interrupted(["train", "--out", "r", "--resume"]).endswith("moca3d train --out r --resume")


def test_status_prints_paths_whole(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(console._state, "quiet", False)
    deep = tmp_path / ("a-long-folder-name-for-a-run/" * 5) / "predict-out"
    deep.mkdir(parents=True)
    (deep / "predictions.jsonl").write_text("")
    write_manifest(deep, "predict", {}, [], {})
    assert len(str(deep)) > 120
    main(["status", str(deep)])
    out = capsys.readouterr().out
    assert any(str(deep) in line for line in out.splitlines()), out
    assert json.loads((deep / "manifest.json").read_text())["kind"] == "predict"


def test_a_table_off_a_terminal_is_laid_out_at_its_own_width(monkeypatch):
    """Rich capped a table at 80 columns off a terminal, folding its headers and cells (a width asked for,
    COLUMNS or a console's own, is kept: `compare` lays its tables out for 80)."""
    import io

    from rich.console import Console

    monkeypatch.setitem(console._state, "quiet", False)
    monkeypatch.delenv("COLUMNS", raising=False)
    buf = io.StringIO()
    monkeypatch.setattr(console, "console", Console(file=buf))
    table = console.PlainTable(title="a table wider than eighty columns once all of its headers are set")
    for name in ("threads asked", "threads used", "cores free", "wall s", "images/s", "wall / 1 thread", "note"):
        table.add_column(name)
    table.add_row("1", "1", "1", "14.28", "0.7", "1.00", "/a/path/that/must/stay/whole/in/the/log/file.jpg")
    console.print_table(table)
    lines = buf.getvalue().splitlines()
    assert any("wall / 1 thread" in line and "threads asked" in line for line in lines), lines
    assert any("/a/path/that/must/stay/whole/in/the/log/file.jpg" in line for line in lines), lines
    narrow = io.StringIO()
    monkeypatch.setattr(console, "console", Console(file=narrow, width=80))
    console.print_table(table)
    assert max(map(len, narrow.getvalue().splitlines())) <= 80


def test_a_two_line_header_breaks_a_cell_keeps_its_escape(capsys):
    table = console.PlainTable("PAG_uv\npx512", "name")
    table.add_row("1.0", "a\nb")
    console.print_table(table)
    out = capsys.readouterr().out
    assert "\\x0a" not in out.split("a\\x0ab")[0] and "px512" in out and "a\\x0ab" in out
