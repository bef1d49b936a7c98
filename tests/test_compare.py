"""`moca3d compare` on three real eval runs (exact GT corners, noisy corners, an Omni3D-format peer),
its refusals, and the self-contained report.html of eval and compare."""

import io
import json
import re
import shutil

import numpy as np
import pytest
from recipes import eval_config
from test_eval_omni3d import perturbed_omni3d
from test_eval_stage import gt_lines, noisy_gt_lines

from moca3d_cli.cli import main
from moca3d_cli.stages.compare import TABLES, collect_rows, run_compare, table_values
from moca3d_cli.stages.evaluate import run_eval


@pytest.fixture(scope="module")
def three_runs(small_pipeline, tmp_path_factory):
    p = small_pipeline
    root = tmp_path_factory.mktemp("runs")
    exact = root / "exact.jsonl"
    exact.write_text("\n".join(gt_lines(p.prepared)) + "\n")
    noisy = root / "noisy.jsonl"
    noisy.write_text("\n".join(noisy_gt_lines(p.prepared, 4.0, 1.1)) + "\n")
    peer = root / "peer.json"
    peer.write_text(json.dumps(perturbed_omni3d(p.prepared)[0]))
    runs = []
    for pred in (exact, noisy, peer):
        run_eval(eval_config(), p.prepared, root / pred.stem, predictions=pred)
        runs.append(root / pred.stem)
    return runs


def test_compare_marks_best_and_second_and_writes_every_format(three_runs, tmp_path, capsys):
    out = tmp_path / "cmp"
    assert main(["compare", *map(str, three_runs), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "Table 1" in printed and "Table 2" in printed and "exact.jsonl" in printed and "peer.json" in printed
    rows = collect_rows(three_runs)
    assert [r.name for r in rows] == ["exact.jsonl", "noisy.jsonl", "peer.json", "box_corners baseline"]
    header, values, ranks, partial = table_values(rows, TABLES[next(iter(TABLES))])
    # the synthetic sources under the paper's names, in the paper's order
    assert [s for s, m in header if m == "PAG_uv"] == ["KITTI", "nuScenes", "Objectron", "SUN RGB-D", "Total"]
    total_pag = header.index(("Total", "PAG_uv"))
    assert ranks[0][total_pag] == 1 and values[0][total_pag] == pytest.approx(0.0, abs=2e-3)
    assert ranks[1][total_pag] == 2                          # noisy corners beat the peer's shifted boxes
    # the peer missed the GT of an image: a different instance set, flagged and never ranked
    assert partial[2][total_pag] and not any(partial[0])
    assert all(r == 0 for r, p in zip(ranks[2], partial[2], strict=True) if p)
    md = (out / "compare.md").read_text()
    assert md.count("| exact.jsonl |") == 2 and "**0" in md and re.search(r"\| _[0-9.]+_ \|", md)
    tex = (out / "compare.tex").read_text()
    assert "\\toprule" in tex and "\\textbf{" in tex and "\\underline{" in tex and "\\bottomrule" in tex
    lines = (out / "compare.csv").read_text().splitlines()
    assert lines[0].startswith("model,run,source,n,n_missed,n_extra") and "nhd_sum" in lines[0] and len(lines) > 4 * 2
    page = (out / "report.html").read_text()
    assert page.count("<table>") >= 2 + 4 and 'class="best"' in page and "data:image/png;base64," in page
    assert not re.search(r"(src|href)=\"(?!data:)", page)


def test_compare_refuses_other_splits_and_artifacts(three_runs, small_pipeline, tmp_path, capsys):
    p = small_pipeline
    val = tmp_path / "val.jsonl"
    from moca3d_cli.data.samples import read_samples

    s = read_samples(p.prepared, split="val")
    lb = s.letterbox.astype(np.float64)
    corners = (s.corners_norm * s.letterbox_px - lb[:, None, 1:3]) / lb[:, None, 0:1]
    val.write_text("\n".join(json.dumps({"ann_id": int(a), "corners_px": c.tolist(), "depths_m": d.astype(float)
                                         .tolist()}) for a, c, d in zip(s.ann_id, corners, s.depth_m, strict=True)))
    run_eval(eval_config(split="val"), p.prepared, tmp_path / "val", predictions=val)
    rc = main(["compare", str(three_runs[0]), str(tmp_path / "val")])
    err = capsys.readouterr().err
    assert rc == 1 and "split 'val'" in err and "'test'" in err
    other = tmp_path / "other"
    shutil.copytree(three_runs[1], other)
    manifest = json.loads((other / "manifest.json").read_text())
    for i in manifest["inputs"]:
        if i["role"] == "prepared":
            i["id"] = "f" * 64
    (other / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(Exception, match="ffffffff") as info:
        run_compare([three_runs[0], other])
    assert "prepared artifact" in str(info.value)


def test_eval_report_is_self_contained(three_runs):
    page = (three_runs[2] / "report.html").read_text()
    assert page.startswith("<!DOCTYPE html>") and "<table>" in page and "TOTAL" in page
    images = re.findall(r'<img src="([^"]+)"', page)
    assert len(images) >= 2 + 2 and all(src.startswith("data:image/png;base64,") for src in images)
    assert "worst by PAG_uv" in page and "worst by IoU3D" in page
    assert not re.search(r"(src|href)=\"(?!data:)", page) and "http://" not in page and "https://" not in page


def test_compare_reads_at_80_columns_with_coverage_and_labels(three_runs, tmp_path):
    from rich.console import Console

    from moca3d_cli import console

    buf = io.StringIO()
    old = console.console
    console.console = Console(file=buf, width=80, color_system=None)
    try:
        texts = run_compare(three_runs, labels=["GT corners", "noisy corners", "perturbed peer"])
    finally:
        console.console = old
    printed = buf.getvalue()
    assert max(len(line) for line in printed.splitlines()) <= 80
    assert "…" not in printed and "NHD_mean" in printed and "sum form is 8x" in printed
    assert "perturbed peer" in printed and "†" in printed and "Coverage" in printed
    peer = next(line for line in printed.splitlines()
                if line.strip("│ ").startswith("perturbed peer") and "†" not in line
                and re.search(r"\d+ +│ +\d+ +│ +\d+", line))
    n_missed = json.loads((three_runs[2] / "metrics.json").read_text())["total"]["n_missed"]
    assert f" {n_missed} " in peer
    assert "| perturbed peer |" in texts["compare.md"] and "| scored | missed | extra |" in texts["compare.md"]
    with pytest.raises(Exception, match="one per run"):
        run_compare(three_runs, labels=["only one"])


def test_compare_escapes_names_for_every_format(three_runs):
    evil = "=HYPERLINK(1)|<b>x</b>_50%&$#{~^}\\"
    texts = run_compare(three_runs[:2], labels=[evil, "+cmd"])
    csv_lines = texts["compare.csv"].splitlines()
    assert all(line.startswith("'") for line in csv_lines[1:] if "HYPERLINK" in line or "cmd" in line)
    assert not any(line.startswith(("=", "+", "-", "@")) for line in csv_lines)
    md = texts["compare.md"]
    assert "<b>" not in md and "&lt;b&gt;" in md and "\\|&lt;b" in md
    tex = texts["compare.tex"]
    assert ("=HYPERLINK(1)|<b>x</b>\\_50\\%\\&\\$\\#\\{\\textasciitilde{}\\textasciicircum{}\\}"
            "\\textbackslash{}") in tex
    assert "<b>" not in texts["report.html"].split("<h2>")[1] and "&lt;b&gt;" in texts["report.html"]


def test_control_characters_in_a_label_are_escaped_in_the_terminal_and_every_file(three_runs):
    from rich.console import Console

    from moca3d_cli import console

    evil = "x\033]0;PWNED\007\033[2Jy\x9b\u202e"
    buf = io.StringIO()
    old = console.console
    console.console = Console(file=buf, width=200, color_system=None)
    try:
        texts = run_compare(three_runs[:2], labels=[evil, "plain"])
    finally:
        console.console = old
    for where, text in {"terminal": buf.getvalue(), **texts}.items():
        assert not re.search("[\x00-\x08\x0b-\x1f\x7f-\x9f\u202e]", text), where
    assert "x\\x1b]0;PWNED\\x07\\x1b[2Jy" in buf.getvalue()
    assert "PWNED" in texts["compare.md"] and "PWNED\\x07" in texts["compare.csv"]
