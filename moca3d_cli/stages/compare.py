"""`moca3d compare RUN_DIR...`: several eval runs side by side in the paper's Table 1 / Table 2 layout.

Table 1 holds the 2D numbers (PAG_uv in 512-letterbox pixels, the reference's number, and PAG_d
in %), Table 2 the 3D ones (NHD in its mean form — the paper's sum form is 8× that, both in the
CSV — and IoU3D); columns are the sources in the paper's order (KITTI, nuScenes, Objectron,
ARKitScenes, SUN RGB-D, Hypersim; others after them) and the total, then each run's coverage
(instances scored, GT missed, extra detections); rows the runs' models (their checkpoint or
predictions file name, or `--label`; a Cube checkpoint adds its box row) and the box-corner
baseline once. The best value of a column is bold, the second underlined (lower is better except
for IoU3D), among the runs that scored the column's full instance set: a run that scored fewer
(its detections missed some GT) is never ranked and its cells carry a dagger (†). Runs scored on
different prepared artifacts or splits are refused.

Printed one metric per table, so that it reads at 80 columns; writes compare.md, compare.csv,
compare.tex (booktabs) and report.html to `out` when given, every name escaped for its format.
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
from ..console import PlainTable, print_table
from ..errors import MocaError
from ..metrics import METRIC_TABLE
from ..text import printable
from . import eval_report as report

PAPER_SOURCES = {"KITTI": "KITTI", "nuScenes": "nuScenes", "Objectron": "Objectron", "ARKitScenes": "ARKitScenes",
                 "SUNRGBD": "SUN RGB-D", "Hypersim": "Hypersim"}
# metric key, column label, higher is better (metrics.METRIC_TABLE); NHD's column names its form
_LABELS = {"nhd": "NHD_mean"}
TABLES = {title: [(k, _LABELS.get(k, METRIC_TABLE[k].label), METRIC_TABLE[k].higher_is_better) for k in keys]
          for title, keys in
          (("Table 1: projected corners (PAG_uv in 512-letterbox px, PAG_d in %)", ("pag_uv_px512", "pag_d_pct")),
           ("Table 2: 3D box (NHD mean form, the paper's sum form is 8x; IoU3D)", ("nhd", "iou3d")))}
TOTAL = "Total"
DAGGER = "†"
FOOTNOTE = (f"Bold: best in the column; underlined: second; {DAGGER}: scored fewer instances than the column's "
            f"full set (missed GT), not ranked.")
COVERAGE = [("scored", "scored"), ("missed", "missed"), ("extra", "extra")]


@dataclass
class Row:
    name: str
    run: Path
    summary: dict          # {"datasets": {...}, "total": {...}}
    extra: int = 0         # detections that matched no GT (Omni3D-format runs)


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


def _check_same(run: Path, key: tuple, first: tuple) -> None:
    if key[0] != first[1]:
        raise MocaError(f"compare: {run} was scored on prepared artifact {key[0]}, {first[0]} on {first[1]}; "
                        f"compare runs of one prepared artifact")
    if key[1] != first[2]:
        raise MocaError(f"compare: {run} was scored on split '{key[1]}', {first[0]} on '{first[2]}' (prepared "
                        f"artifact {key[0]}); compare runs of one split")


def collect_rows(runs: list[Path], baseline: bool = True, labels: list[str] | None = None) -> list[Row]:
    """The table rows of the runs, after checking they were all scored on one prepared artifact and split."""
    if not runs:
        raise MocaError("compare: give at least one eval run directory")
    if labels and len(labels) != len(runs):
        raise MocaError(f"compare: {len(labels)} --label given for {len(runs)} runs; give one per run, in order")
    rows: list[Row] = []
    first = None
    for k, run in enumerate(map(Path, runs)):
        manifest, metrics = _read_run(run)
        key = (_prepared_id(run, manifest), metrics.get("split"))
        if first is None:
            first = (run, *key)
        _check_same(run, key, first)
        # a label or model name is shown in a terminal and written into .md/.tex/.csv: control characters escaped
        name = printable(labels[k] if labels else metrics.get("model_name") or Path(metrics["source"]["path"]).name)
        extra = int((metrics.get("matching") or {}).get("n_extra", 0))
        rows.append(Row(name, run, {"datasets": metrics["datasets"], "total": metrics["total"]}, extra))
        if "cube" in metrics:
            rows.append(Row(f"{name} (Cube box)", run, metrics["cube"], extra))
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


def _block(row: Row, source: str | None) -> dict | None:
    return row.summary["total"] if source is None else row.summary["datasets"].get(source)


def _value(row: Row, source: str | None, key: str) -> float:
    block = _block(row, source)
    v = None if block is None else block.get(key)
    return float("nan") if v is None else float(v)


def _scored(row: Row, source: str | None) -> int:
    block = _block(row, source)
    return 0 if block is None else int(block.get("n", 0))


def table_values(rows: list[Row], metrics: list[tuple[str, str, bool]]):
    """Cells of one table: header [(source label, metric label)], values [row][col], ranks [row][col]
    (1 best, 2 second, 0 otherwise) and partial [row][col] (the row scored fewer instances than the
    column's full set: never ranked, shown with a dagger)."""
    cols = [(label, source, key, m_label, higher) for label, source in columns(rows)
            for key, m_label, higher in metrics]
    values = [[_value(r, source, key) for _, source, key, _, _ in cols] for r in rows]
    full = [max(_scored(r, c[1]) for r in rows) for c in cols]
    partial = [[_scored(r, c[1]) < full[j] for j, c in enumerate(cols)] for r in rows]
    ranks = [[0] * len(cols) for _ in rows]
    for j, (*_, higher) in enumerate(cols):
        ok = [i for i, v in enumerate(values) if math.isfinite(v[j]) and not partial[i][j]]
        distinct = sorted({round(values[i][j], 12) for i in ok}, reverse=higher)
        for i in ok:
            if round(values[i][j], 12) in distinct[:2]:
                ranks[i][j] = distinct.index(round(values[i][j], 12)) + 1
    return [(c[0], c[3]) for c in cols], values, ranks, partial


def coverage(row: Row) -> list[str]:
    total = row.summary["total"]
    return [str(total.get("n", 0)), str(total.get("n_missed", 0)), str(row.extra)]


def _fmt(v: float) -> str:
    return "–" if not math.isfinite(v) else f"{v:.3g}" if abs(v) < 1 else f"{v:.2f}"


def _mark(text: str, rank: int, partial: bool, bold: str, under: str) -> str:
    text = text + DAGGER if partial else text
    return bold.format(text) if rank == 1 else under.format(text) if rank == 2 else text


def _styled(text: str, rank: int, partial: bool):
    """A Rich cell styled as text (a run name holding `[bold]` stays a name, not markup)."""
    from rich.text import Text

    text = text + DAGGER if partial else text
    return Text(text, style="bold" if rank == 1 else "underline" if rank == 2 else "")


def rich_tables(title: str, rows: list[Row], metrics) -> list:
    """One table per metric (sources as columns), then the coverage: each fits 80 columns."""
    header, values, ranks, partial = table_values(rows, metrics)
    out = []
    for key, m_label, _ in metrics:
        t = PlainTable(title=f"{title}: {m_label}", caption=FOOTNOTE if key == metrics[-1][0] else None)
        t.add_column("model", overflow="fold", min_width=12, ratio=2)
        idx = [j for j, (_, m) in enumerate(header) if m == m_label]
        for j in idx:
            t.add_column(header[j][0], justify="right", overflow="fold", min_width=5)
        for i, r in enumerate(rows):
            t.add_row(r.name, *[_styled(_fmt(values[i][j]), ranks[i][j], partial[i][j]) for j in idx])
        out.append(t)
    return out


def coverage_table(rows: list[Row]):
    t = PlainTable(title="Coverage: instances scored, GT missed, extra detections (all sources)")
    t.add_column("model", overflow="fold")
    for _, label in COVERAGE:
        t.add_column(label, justify="right")
    for r in rows:
        t.add_row(r.name, *coverage(r))
    return t


def _md(text: str) -> str:
    """A Markdown table cell: raw HTML escaped, `|` and emphasis/code marks escaped, one line."""
    text = html.escape(str(text), quote=False).replace("\n", " ").replace("\r", " ")
    return "".join("\\" + c if c in "|*_`[]\\" else c for c in text)


def markdown(title: str, rows: list[Row], metrics) -> str:
    header, values, ranks, partial = table_values(rows, metrics)
    lines = [f"**{_md(title)}**", "", "| model | " + " | ".join(_md(f"{s} {m}") for s, m in header)
             + " | " + " | ".join(label for _, label in COVERAGE) + " |",
             "|---|" + "---:|" * (len(header) + len(COVERAGE))]
    for i, r in enumerate(rows):
        cells = [_mark(_fmt(v), k, p, "**{}**", "_{}_") for v, k, p in zip(values[i], ranks[i], partial[i],
                                                                            strict=True)]
        lines.append(f"| {_md(r.name)} | " + " | ".join(cells + coverage(r)) + " |")
    return "\n".join(lines + ["", _md(FOOTNOTE)]) + "\n"


_TEX = {"\\": "\\textbackslash{}", "^": "\\textasciicircum{}", "~": "\\textasciitilde{}",
        **{c: "\\" + c for c in "&%$#_{}"}}


def _tex(text: str) -> str:
    return "".join(_TEX.get(c, c) for c in str(text)).replace(DAGGER, "$^\\dagger$")


def latex(title: str, rows: list[Row], metrics) -> str:
    header, values, ranks, partial = table_values(rows, metrics)
    per = len(metrics)
    sources = [s for s, _ in header[::per]]
    n_cov = len(COVERAGE)
    out = ["\\begin{table}[t]", "\\centering", f"\\caption{{{_tex(title)}}}",
           "\\begin{tabular}{l" + "r" * (len(header) + n_cov) + "}", "\\toprule",
           " & " + " & ".join(f"\\multicolumn{{{per}}}{{c}}{{{_tex(s)}}}" for s in sources)
           + f" & \\multicolumn{{{n_cov}}}{{c}}{{coverage}} \\\\",
           " ".join(f"\\cmidrule(lr){{{2 + i * per}-{1 + (i + 1) * per}}}" for i in range(len(sources))),
           "Model & " + " & ".join(_tex(m) for _, m in header) + " & "
           + " & ".join(label for _, label in COVERAGE) + " \\\\", "\\midrule"]
    for i, r in enumerate(rows):
        cells = [_mark(_fmt(v), k, p, "\\textbf{{{}}}", "\\underline{{{}}}")
                 for v, k, p in zip(values[i], ranks[i], partial[i], strict=True)]
        out.append(f"{_tex(r.name)} & " + _tex_cells(cells + coverage(r)) + " \\\\")
    out += ["\\bottomrule", "\\end{tabular}", "\\par\\smallskip{\\footnotesize " + _tex(FOOTNOTE) + "}", "\\end{table}"]
    return "\n".join(out) + "\n"


def _tex_cells(cells: list[str]) -> str:
    return " & ".join(cells).replace("–", "--").replace(DAGGER, "$^\\dagger$")


def _csv_cell(value):
    """A spreadsheet formula never starts a text cell: = + - @ (and tab, CR) are prefixed with '."""
    if isinstance(value, str) and value[:1] in ("=", "+", "-", "@", "\t", "\r"):
        try:
            float(value)
            return value
        except ValueError:
            return "'" + value
    return value


def csv_text(rows: list[Row]) -> str:
    """Long form: one line per model and source (and Total) with the table metrics (NHD in both
    forms) and counts."""
    buf = io.StringIO()
    keys = [k for metrics in TABLES.values() for k, _, _ in metrics] + ["nhd_sum"]
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["model", "run", "source", "n", "n_missed", "n_extra", *keys])
    for r in rows:
        for label, source in columns(rows):
            block = _block(r, source)
            if block is not None:
                writer.writerow([_csv_cell(c) for c in [r.name, printable(r.run), label, block.get("n"),
                                                        block.get("n_missed", 0), r.extra if source is None else "",
                                                        *[_fmt(_value(r, source, k)) for k in keys]]])
    return buf.getvalue()


def html_table(title: str, rows: list[Row], metrics) -> str:
    header, values, ranks, partial = table_values(rows, metrics)
    head = "".join(f"<th>{html.escape(s)}<br>{html.escape(m)}</th>" for s, m in header)
    head += "".join(f"<th>{label}</th>" for _, label in COVERAGE)
    body = "".join(f"<tr><td>{html.escape(r.name)}</td>"
                   + "".join(f"<td class=\"{('', 'best', 'second')[k]}\">{_fmt(v)}{DAGGER if p else ''}</td>"
                             for v, k, p in zip(values[i], ranks[i], partial[i], strict=True))
                   + "".join(f"<td>{c}</td>" for c in coverage(r)) + "</tr>"
                   for i, r in enumerate(rows))
    return f"<h2>{html.escape(title)}</h2><table><tr><th>model</th>{head}</tr>{body}</table>"


def html_report(rows: list[Row]) -> str:
    parts = [html_table(title, rows, metrics) for title, metrics in TABLES.items()]
    parts.append(f"<p>{html.escape(FOOTNOTE)}</p><div class=\"runs\">")
    for r in rows:
        plot = r.run / "plots" / "per_dataset.png"
        img = f"<img src=\"{report.file_data_uri(plot)}\" alt=\"per-dataset plot\">" if plot.is_file() else ""
        parts.append(f"<div><h3>{html.escape(r.name)}</h3>{report.html_summary_table(r.summary)}{img}</div>")
    parts.append("</div>")
    return report.html_page("moca3d compare", "".join(parts))


def run_compare(runs: list[Path], out: Path | None = None, *, baseline: bool = True, overwrite: bool = False,
                labels: list[str] | None = None) -> dict[str, str]:
    """Print the tables; with `out`, write them as Markdown, CSV, LaTeX and HTML. Returns the texts by file name."""
    rows = collect_rows(list(runs), baseline, labels)
    if out is not None and Path(out).exists() and not overwrite and (Path(out).is_file() or any(Path(out).iterdir())):
        raise MocaError(f"{out}: already exists; choose another --out or pass --overwrite")
    texts = {"compare.md": "\n".join(markdown(t, rows, m) for t, m in TABLES.items()),
             "compare.tex": "\n".join(latex(t, rows, m) for t, m in TABLES.items()),
             "compare.csv": csv_text(rows),
             "report.html": html_report(rows)}
    for title, metrics in TABLES.items():
        for t in rich_tables(title, rows, metrics):
            print_table(t)
    print_table(coverage_table(rows))
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        for name, text in texts.items():
            write_atomic(out / name, text)
    return texts
