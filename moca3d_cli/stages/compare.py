"""`moca3d compare RUN_DIR...`: several eval runs side by side in the paper's Table 1 / Table 2 layout.

Table 1 holds the 2D numbers (PAG_uv in 512-letterbox pixels, the reference's number, and PAG_d
in %), Table 2 the 3D ones (NHD, IoU3D); columns are the sources in the paper's order (KITTI,
nuScenes, Objectron, ARKitScenes, SUN RGB-D, Hypersim; others after them) and the total, rows the
runs' models (their checkpoint or predictions file name; a Cube checkpoint adds its box row) and
the box-corner baseline once. The best value of a column is bold, the second underlined (lower is
better except for IoU3D). Runs scored on different prepared artifacts or splits are refused.

Writes compare.md, compare.csv, compare.tex (booktabs) and report.html to `out` when given.
"""

from __future__ import annotations

import csv
import html
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

from ..artifacts import read_manifest, write_atomic
from ..console import print_table
from ..errors import MocaError
from ..metrics import METRIC_TABLE
from . import eval_report as report

PAPER_SOURCES = {"KITTI": "KITTI", "nuScenes": "nuScenes", "Objectron": "Objectron", "ARKitScenes": "ARKitScenes",
                 "SUNRGBD": "SUN RGB-D", "Hypersim": "Hypersim"}
# metric key, column label, higher is better (metrics.METRIC_TABLE)
TABLES = {title: [(k, METRIC_TABLE[k].label, METRIC_TABLE[k].higher_is_better) for k in keys] for title, keys in
          (("Table 1: projected corners (PAG_uv in 512-letterbox px, PAG_d in %)", ("pag_uv_px512", "pag_d_pct")),
           ("Table 2: 3D box (NHD, IoU3D)", ("nhd", "iou3d")))}
TOTAL = "Total"


@dataclass
class Row:
    name: str
    run: Path
    summary: dict          # {"datasets": {...}, "total": {...}}


_BY_LOWER = {k.lower(): v for k, v in PAPER_SOURCES.items()}


def _paper_name(source: str) -> str:
    """KITTI, SynKITTI (the synthetic stand-in) -> KITTI; SynNuScenes -> nuScenes; SUNRGBD -> SUN RGB-D;
    others as they are."""
    bare = source[3:] if source.startswith("Syn") and source[3:].lower() in _BY_LOWER else source
    return _BY_LOWER.get(bare.lower(), bare)


def _read_run(run: Path) -> tuple[dict, dict]:
    manifest = read_manifest(run, "eval")
    path = run / "metrics.json"
    try:
        metrics = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise MocaError(f"{path}: cannot read the eval metrics ({exc})") from None
    return manifest, metrics


def _prepared_id(run: Path, manifest: dict) -> str:
    ids = [i.get("id") for i in manifest.get("inputs", []) if i.get("role") == "prepared"]
    if not ids:
        raise MocaError(f"{run / 'manifest.json'}: records no prepared input; not an eval run of this tool")
    return str(ids[0])


def collect_rows(runs: list[Path], baseline: bool = True) -> list[Row]:
    """The table rows of the runs, after checking they were all scored on one prepared artifact and split."""
    if not runs:
        raise MocaError("compare: give at least one eval run directory")
    rows: list[Row] = []
    first = None
    for run in map(Path, runs):
        manifest, metrics = _read_run(run)
        key = (_prepared_id(run, manifest), metrics.get("split"))
        if first is None:
            first = (run, *key)
        elif key[0] != first[1]:
            raise MocaError(f"compare: {run} was scored on prepared artifact {key[0]}, {first[0]} on {first[1]}; "
                            f"compare runs of one prepared artifact")
        elif key[1] != first[2]:
            raise MocaError(f"compare: {run} was scored on split '{key[1]}', {first[0]} on '{first[2]}' (prepared "
                            f"artifact {key[0]}); compare runs of one split")
        name = metrics.get("model_name") or Path(metrics["source"]["path"]).name
        rows.append(Row(name, run, {"datasets": metrics["datasets"], "total": metrics["total"]}))
        if "cube" in metrics:
            rows.append(Row(f"{name} (Cube box)", run, metrics["cube"]))
    names = [r.name for r in rows]
    for r in rows:                               # two runs of checkpoints called best.safetensors
        if names.count(r.name) > 1:
            r.name = f"{r.name} [{r.run.name}]"
    if baseline:
        _, metrics = _read_run(Path(runs[0]))
        rows.append(Row(f"{metrics['baseline']['name']} baseline", Path(runs[0]), metrics["baseline"]))
    return rows


def columns(rows: list[Row]) -> list[tuple[str, str | None]]:
    """(label, raw source name or None for the total), in the paper's order."""
    raw = sorted({s for r in rows for s in r.summary["datasets"]})
    order = list(PAPER_SOURCES.values())
    raw.sort(key=lambda s: (order.index(_paper_name(s)) if _paper_name(s) in order else len(order), s))
    return [(_paper_name(s), s) for s in raw] + [(TOTAL, None)]


def _value(row: Row, source: str | None, key: str) -> float:
    block = row.summary["total"] if source is None else row.summary["datasets"].get(source)
    v = None if block is None else block.get(key)
    return float("nan") if v is None else float(v)


def table_values(rows: list[Row], metrics: list[tuple[str, str, bool]]):
    """Cells of one table: header [(source label, metric label)], values [row][col], ranks [row][col]
    (1 best, 2 second, 0 otherwise)."""
    cols = [(label, source, key, m_label, higher) for label, source in columns(rows)
            for key, m_label, higher in metrics]
    values = [[_value(r, source, key) for _, source, key, _, _ in cols] for r in rows]
    ranks = [[0] * len(cols) for _ in rows]
    for j, (*_, higher) in enumerate(cols):
        distinct = sorted({round(v[j], 12) for v in values if math.isfinite(v[j])}, reverse=higher)
        for i, v in enumerate(values):
            if math.isfinite(v[j]) and round(v[j], 12) in distinct[:2]:
                ranks[i][j] = distinct.index(round(v[j], 12)) + 1
    return [(c[0], c[3]) for c in cols], values, ranks


def _fmt(v: float) -> str:
    return "–" if not math.isfinite(v) else f"{v:.3g}" if abs(v) < 1 else f"{v:.2f}"


def rich_table(title: str, rows: list[Row], metrics):
    from rich.table import Table

    header, values, ranks = table_values(rows, metrics)
    t = Table(title=title)
    t.add_column("model", no_wrap=True)
    for source, m in header:
        t.add_column(f"{source}\n{m}", justify="right")
    for r, vals, rk in zip(rows, values, ranks, strict=True):
        t.add_row(r.name, *[f"[bold]{_fmt(v)}[/bold]" if k == 1 else f"[underline]{_fmt(v)}[/underline]" if k == 2
                            else _fmt(v) for v, k in zip(vals, rk, strict=True)])
    return t


def markdown(title: str, rows: list[Row], metrics) -> str:
    header, values, ranks = table_values(rows, metrics)
    lines = [f"**{title}**", "", "| model | " + " | ".join(f"{s} {m}" for s, m in header) + " |",
             "|---|" + "---:|" * len(header)]
    for r, vals, rk in zip(rows, values, ranks, strict=True):
        cells = [f"**{_fmt(v)}**" if k == 1 else f"_{_fmt(v)}_" if k == 2 else _fmt(v)
                 for v, k in zip(vals, rk, strict=True)]
        lines.append(f"| {r.name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _tex(text: str) -> str:
    return "".join("\\" + c if c in "&%$#_{}" else c for c in text)


def latex(title: str, rows: list[Row], metrics) -> str:
    header, values, ranks = table_values(rows, metrics)
    per = len(metrics)
    sources = [s for s, _ in header[::per]]
    out = ["\\begin{table}[t]", "\\centering", f"\\caption{{{_tex(title)}}}", "\\begin{tabular}{l" + "r" * len(header)
           + "}", "\\toprule",
           " & " + " & ".join(f"\\multicolumn{{{per}}}{{c}}{{{_tex(s)}}}" for s in sources) + " \\\\",
           " ".join(f"\\cmidrule(lr){{{2 + i * per}-{1 + (i + 1) * per}}}" for i in range(len(sources))),
           "Model & " + " & ".join(_tex(m) for _, m in header) + " \\\\", "\\midrule"]
    for r, vals, rk in zip(rows, values, ranks, strict=True):
        cells = [f"\\textbf{{{_fmt(v)}}}" if k == 1 else f"\\underline{{{_fmt(v)}}}" if k == 2 else _fmt(v)
                 for v, k in zip(vals, rk, strict=True)]
        out.append(f"{_tex(r.name)} & " + " & ".join(cells).replace("–", "--") + " \\\\")
    out += ["\\bottomrule", "\\end{tabular}", "\\end{table}"]
    return "\n".join(out) + "\n"


def csv_text(rows: list[Row]) -> str:
    """Long form: one line per model and source (and Total) with the four table metrics and counts."""
    buf = io.StringIO()
    keys = [k for metrics in TABLES.values() for k, _, _ in metrics]
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["model", "run", "source", "n", "n_missed", *keys])
    for r in rows:
        for label, source in columns(rows):
            block = r.summary["total"] if source is None else r.summary["datasets"].get(source)
            if block is not None:
                writer.writerow([r.name, str(r.run), label, block.get("n"), block.get("n_missed", 0),
                                 *[_fmt(_value(r, source, k)) for k in keys]])
    return buf.getvalue()


def html_table(title: str, rows: list[Row], metrics) -> str:
    header, values, ranks = table_values(rows, metrics)
    head = "".join(f"<th>{html.escape(s)}<br>{html.escape(m)}</th>" for s, m in header)
    body = "".join(f"<tr><td>{html.escape(r.name)}</td>"
                   + "".join(f"<td class=\"{('', 'best', 'second')[k]}\">{_fmt(v)}</td>"
                             for v, k in zip(vals, rk, strict=True)) + "</tr>"
                   for r, vals, rk in zip(rows, values, ranks, strict=True))
    return f"<h2>{html.escape(title)}</h2><table><tr><th>model</th>{head}</tr>{body}</table>"


def html_report(rows: list[Row]) -> str:
    parts = [html_table(title, rows, metrics) for title, metrics in TABLES.items()]
    parts.append("<p>Bold: best in the column; underlined: second.</p><div class=\"runs\">")
    for r in rows:
        plot = r.run / "plots" / "per_dataset.png"
        img = f"<img src=\"{report.file_data_uri(plot)}\" alt=\"per-dataset plot\">" if plot.is_file() else ""
        parts.append(f"<div><h3>{html.escape(r.name)}</h3>{report.html_summary_table(r.summary)}{img}</div>")
    parts.append("</div>")
    return report.html_page("moca3d compare", "".join(parts))


def run_compare(runs: list[Path], out: Path | None = None, *, baseline: bool = True,
                overwrite: bool = False) -> dict[str, str]:
    """Print both tables; with `out`, write them as Markdown, CSV, LaTeX and HTML. Returns the texts by file name."""
    rows = collect_rows(list(runs), baseline)
    if out is not None and Path(out).exists() and not overwrite and (Path(out).is_file() or any(Path(out).iterdir())):
        raise MocaError(f"{out}: already exists; choose another --out or pass --overwrite")
    texts = {"compare.md": "\n".join(markdown(t, rows, m) for t, m in TABLES.items()),
             "compare.tex": "\n".join(latex(t, rows, m) for t, m in TABLES.items()),
             "compare.csv": csv_text(rows),
             "report.html": html_report(rows)}
    for title, metrics in TABLES.items():
        print_table(rich_table(title, rows, metrics))
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        for name, text in texts.items():
            write_atomic(out / name, text)
    return texts
