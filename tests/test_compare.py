"""`moca3d compare` on three real eval runs (exact GT corners, noisy corners, an Omni3D-format peer),
its refusals, and the self-contained report.html of eval and compare."""

import csv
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
from moca3d_cli.config.eval import CompareConfig
from moca3d_cli.stages.eval.compare import TABLES, collect_rows, run_compare, table_values
from moca3d_cli.stages.eval.evaluate import run_eval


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
    assert "PAG_uv (px) ↓" in printed and "IoU3D ↑" in printed
    rows = collect_rows(three_runs)
    assert [r.name for r in rows] == ["exact.jsonl", "noisy.jsonl", "peer.json", "box_corners baseline"]
    pag = TABLES[next(iter(TABLES))]
    header, values, ranks, marks = table_values(rows, pag)
    # the sources as the data names them (the synthetic stand-ins stay Syn*), in the paper's order
    assert [s for s, c in header if c.label == "PAG_uv"] == ["SynKITTI", "SynNuScenes", "SynObjectron", "SynSUNRGBD",
                                                            "Total"]
    total_pag = header.index(("Total", pag[0]))
    assert ranks[0][total_pag] == 1 and values[0][total_pag] == pytest.approx(0.0, abs=2e-3)
    assert ranks[1][total_pag] == 2                          # noisy corners beat the peer's shifted boxes
    # the peer missed the GT of an image: a different instance set, flagged and never ranked
    assert marks[2][total_pag] == "†" and not any(marks[0])
    assert all(r == 0 for r, m in zip(ranks[2], marks[2], strict=True) if m)
    assert not any(ranks[3]) and not any(marks[3])             # the baseline: shown, never ranked nor flagged
    md = (out / "compare.md").read_text()
    assert md.count("| exact.jsonl |") == 2 and "**0.00**" in md and re.search(r"\| <u>[0-9]+\.[0-9]{2}</u> \|", md)
    assert "underlined" in md and not re.search(r"(?<![\\\w])_[0-9.]+_", md)      # no italic passing for underline
    tex = (out / "compare.tex").read_text()
    assert "\\toprule" in tex and "\\textbf{" in tex and "\\underline{" in tex and "\\bottomrule" in tex
    lines = (out / "compare.csv").read_text().splitlines()
    assert lines[0].startswith("model,run,source,baseline,n,n_missed,n_extra") and "nhd_sum" in lines[0]
    assert len(lines) > 4 * 2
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
    assert "…" not in printed, printed
    assert "Table 2: 3D boxes: NHD ↓" in printed and "PAG_d (%) ↓" in printed and "IoU3D ↑" in printed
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


def _md_cells(md: str, head: str) -> list[str]:
    """The value cells under every column whose header holds `head`, in a compare.md."""
    out = []
    for block in md.split("**Table")[1:]:
        lines = [ln for ln in block.splitlines() if ln.startswith("|")]
        cols = [c.strip().replace("\\_", "_") for c in lines[0].strip("|").split("|")]
        for ln in lines[2:]:
            cells = [c.strip() for c in ln.strip("|").split("|")]
            out += [re.sub(r"</?u>|\*\*|[†‡]", "", cells[j]) for j, c in enumerate(cols) if head in c]
    return out


def test_tables_are_ready_to_paste(three_runs, tmp_path):
    metrics = json.loads((three_runs[1] / "metrics.json").read_text())
    texts = run_compare(three_runs[:2], tmp_path / "mean")
    md = texts["compare.md"]
    # fixed decimals per metric down every column: px and % 2, IoU3D and NHD 3
    for head, decimals in (("PAG_uv (px) ↓", 2), ("PAG_d (%) ↓", 2), ("IoU3D ↑", 3), ("NHD ↓", 3)):
        cells = [c for c in _md_cells(md, head) if c != "–"]
        assert cells and all(re.fullmatch(rf"\d+\.\d{{{decimals}}}", c) for c in cells), (head, cells)
    # the CSV at full precision: the total reads back as metrics.json's number
    rows = list(csv.DictReader(io.StringIO(texts["compare.csv"])))
    total = next(r for r in rows if r["model"] == "noisy.jsonl" and r["source"] == "Total")
    assert float(total["pag_uv_px512"]) == metrics["total"]["pag_uv_px512"]
    assert float(total["nhd_sum"]) == metrics["total"]["nhd_sum"]
    # LaTeX numbers its own tables: the caption does not say "Table 1" again; the packages are named
    tex = texts["compare.tex"]
    assert "\\caption{Table" not in tex and "\\usepackage{booktabs}" in tex.splitlines()[0]
    assert "$\\downarrow$" in tex and "\\underline{" in tex
    # the paper's NHD sum form, by the recipe key on the command line
    assert main(["compare", *map(str, three_runs[:2]), "compare.nhd=sum", "--out", str(tmp_path / "sum")]) == 0
    summed = (tmp_path / "sum" / "compare.md").read_text()
    assert "NHD (sum) ↓" in summed and "NHD ↓" not in summed
    assert f"{metrics['total']['nhd_sum']:.3f}" in _md_cells(summed, "NHD (sum)")
    with pytest.raises(Exception, match="compare.nhd"):
        run_compare(three_runs[:2], cfg=CompareConfig(nhd="median"))


def test_latex_compiles_and_markdown_underlines(three_runs, tmp_path):
    import subprocess

    from moca3d_cli.stages.eval.compare import TEX_PACKAGES

    texts = run_compare(three_runs, tmp_path / "cmp", labels=["GT corners", "noisy corners", "perturbed peer"])
    assert "<u>" in texts["compare.md"] and "underlined" in texts["compare.md"]
    if shutil.which("pdflatex") is None:
        pytest.skip("pdflatex is not installed (Debian: apt-get install texlive-latex-base texlive-latex-recommended)")
    doc = tmp_path / "cmp" / "paper.tex"
    doc.write_text("\\documentclass{article}\n" + "".join(f"\\usepackage{{{p}}}\n" for p in TEX_PACKAGES)
                   + "\\begin{document}\n\\input{compare.tex}\n\\end{document}\n")
    done = subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error", doc.name], cwd=doc.parent,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout[-3000:]
    assert (doc.parent / "paper.pdf").stat().st_size > 1000
    log = (doc.parent / "paper.log").read_text(errors="replace")
    assert "Overfull \\hbox" not in log and "Missing character" not in log


def test_ap_columns_and_a_run_over_some_sources(small_pipeline, three_runs, tmp_path):
    from test_eval_cubercnn import cubercnn_file

    p = small_pipeline
    path, _ = cubercnn_file(p.prepared, tmp_path / "output" / "inference" / "omni3d_test")
    run_eval(eval_config(), p.prepared, tmp_path / "ap", predictions=path, ap=True)
    sources = sorted(json.loads((three_runs[0] / "metrics.json").read_text())["datasets"])
    from moca3d_cli.data.samples import read_samples

    s = read_samples(p.prepared, split="test")
    theirs = set(s.ann_id[np.isin(s.dataset, sources[:2])].tolist())
    exact = tmp_path / "exact.jsonl"
    exact.write_text("\n".join(ln for ln in gt_lines(p.prepared) if json.loads(ln)["ann_id"] in theirs) + "\n")
    run_eval(eval_config(datasets=sources[:2]), p.prepared, tmp_path / "some", predictions=exact)
    texts = run_compare([three_runs[1], tmp_path / "ap", tmp_path / "some"], labels=["noisy", "cube", "some"])
    md = texts["compare.md"]
    assert "Table 3" in md and "AP3D@25 (%) ↑" in md and "AP3D@50 (%) ↑" in md
    ap_block = md.split("**Table 3")[1]
    assert "| cube |" in ap_block and "| noisy |" not in ap_block        # only the runs that have AP
    ap = json.loads((tmp_path / "ap" / "ap.json").read_text())
    assert f"{ap['total']['AP3D']:.2f}" in ap_block
    rows = collect_rows([three_runs[1], tmp_path / "ap", tmp_path / "some"], labels=["noisy", "cube", "some"])
    header, values, ranks, marks = table_values(rows, TABLES[next(iter(TABLES))])
    total = [j for j, (s, _) in enumerate(header) if s == "Total"]
    # scored only two sources, missed nothing: ‡ on its total (not the "missed GT" dagger), not ranked
    assert all(marks[2][j] == "‡" and ranks[2][j] == 0 for j in total)
    assert "| some |" in md and re.search(r"\| some \|.*\| \d+ \| 0 \| 0 \|", md)
    csv_rows = list(csv.DictReader(io.StringIO(texts["compare.csv"])))
    assert float(next(r for r in csv_rows if r["model"] == "cube" and r["source"] == "Total")["AP3D"]) == \
        ap["total"]["AP3D"]


def test_identical_prepared_data_compares(small_pipeline, three_runs, tmp_path, capsys):
    # another prepare of byte-identical data under params that did nothing: another id, the same files
    p = small_pipeline
    copy = tmp_path / "prepared"
    shutil.copytree(p.prepared, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["params"]["sam2_checkpoint"], manifest["id"] = "elsewhere/sam2.pt", "e" * 64
    (copy / "manifest.json").write_text(json.dumps(manifest))
    exact = tmp_path / "exact.jsonl"
    exact.write_text("\n".join(gt_lines(p.prepared)) + "\n")
    run_eval(eval_config(), copy, tmp_path / "copy", predictions=exact)
    assert main(["compare", str(three_runs[0]), str(tmp_path / "copy")]) == 0
    # the same artifact with one file changed is other data
    manifest["outputs"][0]["sha256"] = "0" * 64
    (copy / "manifest.json").write_text(json.dumps(manifest))
    capsys.readouterr()
    assert main(["compare", str(three_runs[0]), str(tmp_path / "copy")]) == 1
    assert "their files differ" in capsys.readouterr().err
