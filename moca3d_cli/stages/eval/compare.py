"""`moca3d compare RUN_DIR...`: several eval runs side by side in the paper's Table 1 / Table 2 layout.

Table 1 holds the 2D numbers (PAG_uv in 512-letterbox pixels, the reference's number, and PAG_d
in %), Table 2 the 3D ones (NHD in the form `compare.nhd` names: mean, or the paper's sum form,
8× the mean; IoU3D), and Table 3, when the runs were scored with `eval --ap`, Omni3D's AP2D, AP3D,
AP3D@25 and AP3D@50 (%). Every header names its metric, its unit and its direction (↓ lower is
better, ↑ higher); each metric has its fixed decimals (px and % 2, NHD and IoU3D 3, AP 2), the CSV
its full precision; a metric's table, unit and decimals are its entry in metrics.METRIC_TABLE.
Columns are the sources under the names the data has (in the paper's order: KITTI, nuScenes,
Objectron, ARKitScenes, SUN RGB-D, Hypersim, a synthetic `Syn<Name>` beside its name; others after
them) and the total, then each run's coverage (instances scored, GT missed in the sources it
scored, extra detections); rows the runs' models (their checkpoint or
predictions file name, or `--label`; a Cube checkpoint adds its box row) and the baselines, shown
for context and never ranked. The best value of a column is bold, the second underlined (`<u>` in
Markdown, `\\underline` in LaTeX), among the runs that scored the column's full instance set: a run
that missed GT there is not ranked and its cell carries a dagger (†); one that scored only some
sources (eval.datasets) carries ‡ in the total, not ranked either (AP counts a miss in its number
and is ranked as it is). Runs scored on different prepared data or splits are refused; two
prepared artifacts whose files are byte-identical are the same data (compare_runs.py).

Printed one metric per table, so that it reads at 80 columns; writes compare.md, compare.csv,
compare.tex (booktabs and graphicx; it compiles as written inside a document that loads them) and
report.html to `out` when given, every name escaped for its format (`row_label` makes every row
name, in one place).
"""

from __future__ import annotations

import html
import math
from dataclasses import dataclass
from pathlib import Path

from ...artifacts import write_atomic, writers
from ...config.eval import CompareConfig
from ...console import PlainTable, print_table
from ...errors import MocaError
from ...metrics import METRIC_TABLE
from ...text import printable
from . import report as report
from .compare_runs import Row, collect_rows

PAPER_SOURCES = ("KITTI", "nuScenes", "Objectron", "ARKitScenes", "SUNRGBD", "Hypersim")


@dataclass(frozen=True)
class Column:
    """One metric of a table: its key (metrics.json, or ap.json with `ap`), label, unit, direction, decimals."""

    key: str
    label: str
    unit: str
    higher: bool
    decimals: int
    ap: bool = False

    @property
    def arrow(self) -> str:
        return "↑" if self.higher else "↓"

    def head(self) -> str:
        return f"{self.label} ({self.unit}) {self.arrow}" if self.unit else f"{self.label} {self.arrow}"


AP_COLUMNS = [Column(k, k, "%", True, 2, ap=True) for k in ("AP2D", "AP3D", "AP3D@25", "AP3D@50")]
# The paper's tables by Metric.paper_table, and the metric of each form `compare.nhd` names.
PAPER_TABLES = {1: "Table 1: Projected corners", 2: "Table 2: 3D boxes"}
NHD_FORMS = {"mean": "nhd", "sum": "nhd_sum"}


def paper_metrics(nhd: str | None = None) -> list[tuple[int, Column]]:
    """(paper table, column) of each metric the paper's tables hold; NHD only in the form `nhd` names, or both."""
    left_out = set(NHD_FORMS.values()) - {NHD_FORMS[nhd]} if nhd else set()
    return [(m.paper_table, Column(m.key, m.label, m.unit if m.paper_unit is None else m.paper_unit,
                                   m.higher_is_better, m.decimals))
            for m in METRIC_TABLE.values() if m.paper_table and m.key not in left_out]


def tables(nhd: str = "mean", ap: bool = False) -> dict[str, list[Column]]:
    """The tables by title: Table 1 and 2, and Table 3 (AP) with `ap`; NHD in the form `nhd` names."""
    held = paper_metrics(nhd)
    out = {title: [c for k, c in held if k == number] for number, title in PAPER_TABLES.items()}
    out = {title: cols for title, cols in out.items() if cols}
    if ap:
        out["Table 3: Omni3D detection AP"] = AP_COLUMNS
    return out


TABLES = tables()
TOTAL = "Total"
DAGGER = "†"
SUBSET = "‡"
UNITS = "px: 512-letterbox pixels; ↓ lower is better, ↑ higher"
FOOTNOTE = (f"Bold: best in the column; underlined: second; {DAGGER}: missed GT in the column (scored fewer "
            f"instances than its full set), not ranked; {SUBSET}: scored only some sources, not ranked; baselines "
            f"are not ranked.")
COVERAGE = [("scored", "scored"), ("missed", "missed"), ("extra", "extra")]


def source_order(source: str) -> tuple[int, str]:
    """The paper's order; `Syn<Name>` (the synthetic stand-in) sorts with <Name>; others after, by name."""
    bare = source[3:] if source.startswith("Syn") and source[3:].lower() in {s.lower() for s in PAPER_SOURCES} \
        else source
    order = [s.lower() for s in PAPER_SOURCES]
    return (order.index(bare.lower()) if bare.lower() in order else len(order), source)


def columns(rows: list[Row]) -> list[tuple[str, str | None]]:
    """(label, source name or None for the total): the sources as the data names them, in the paper's order."""
    raw = sorted({s for r in rows for s in r.summary["datasets"]} | {s for r in rows if r.ap for s in r.ap["datasets"]},
                 key=source_order)
    return [(s, s) for s in raw] + [(TOTAL, None)]


def _block(row: Row, source: str | None, ap: bool = False) -> dict | None:
    summary = row.ap if ap else row.summary
    if summary is None:
        return None
    return summary["total"] if source is None else summary["datasets"].get(source)


def _value(row: Row, source: str | None, column: Column) -> float:
    block = _block(row, source, column.ap)
    v = None if block is None else block.get(column.key)
    return float("nan") if v is None else float(v)


def _scored(row: Row, source: str | None) -> int:
    block = _block(row, source)
    return 0 if block is None else int(block.get("n", 0))


def _sources(row: Row) -> set:
    return set(row.summary["datasets"])


def _mark_of(rows: list[Row], i: int, source: str | None, full: int, every_source: set) -> str:
    """'' (ranked), DAGGER (missed GT in the column) or SUBSET (the total over only some sources)."""
    r = rows[i]
    if _scored(r, source) >= full:
        return ""
    if source is None and _sources(r) < every_source and not int(r.summary["total"].get("n_missed", 0)):
        return SUBSET
    return DAGGER


def table_values(rows: list[Row], metrics: list[Column]):
    """Cells of one table: header [(source label, column)], values [row][col], ranks [row][col] (1 best,
    2 second, 0 otherwise) and marks [row][col] ('' or DAGGER / SUBSET: not ranked, module docstring).
    Baselines are never ranked; AP columns are ranked as they are (a miss is in the number)."""
    cols = [(label, source, c) for label, source in columns(rows) for c in metrics]
    values = [[_value(r, source, c) for _, source, c in cols] for r in rows]
    every_source = set().union(*(_sources(r) for r in rows if not r.baseline)) if rows else set()
    full = [max((_scored(r, source) for r in rows), default=0) for _, source, _ in cols]
    marks = [["" if c.ap or r.baseline else _mark_of(rows, i, source, full[j], every_source)
              for j, (_, source, c) in enumerate(cols)] for i, r in enumerate(rows)]
    ranks = [[0] * len(cols) for _ in rows]
    for j, (_, _, c) in enumerate(cols):
        ok = [i for i, v in enumerate(values) if math.isfinite(v[j]) and not marks[i][j] and not rows[i].baseline]
        distinct = sorted({round(values[i][j], 12) for i in ok}, reverse=c.higher)
        for i in ok:
            if round(values[i][j], 12) in distinct[:2]:
                ranks[i][j] = distinct.index(round(values[i][j], 12)) + 1
    return [(label, c) for label, _, c in cols], values, ranks, marks


def coverage(row: Row) -> list[str]:
    total = row.summary["total"]
    return [str(total.get("n", 0)), str(total.get("n_missed", 0)), str(row.extra)]


def _fmt(v: float, column: Column) -> str:
    return "–" if not math.isfinite(v) else f"{v:.{column.decimals}f}"


def _mark(text: str, rank: int, mark: str, bold: str, under: str) -> str:
    text = text + mark
    return bold.format(text) if rank == 1 else under.format(text) if rank == 2 else text


def _styled(text: str, rank: int, mark: str):
    """A Rich cell styled as text (a run name holding `[bold]` stays a name, not markup)."""
    from rich.text import Text

    return Text(text + mark, style="bold" if rank == 1 else "underline" if rank == 2 else "")


def rich_tables(title: str, rows: list[Row], metrics: list[Column], last: bool = False) -> list:
    """One table per metric (sources as columns): each fits 80 columns."""
    header, values, ranks, marks = table_values(rows, metrics)
    out = []
    for c in metrics:
        t = PlainTable(title=f"{title}: {c.head()}", caption=FOOTNOTE if last and c == metrics[-1] else None)
        t.add_column("model", overflow="fold", min_width=12, ratio=2)
        idx = [j for j, (_, col) in enumerate(header) if col == c]
        for j in idx:
            t.add_column(header[j][0], justify="right", overflow="fold", min_width=5)
        for i, r in enumerate(rows):
            if c.ap and r.ap is None:
                continue
            t.add_row(r.name, *[_styled(_fmt(values[i][j], c), ranks[i][j], marks[i][j]) for j in idx])
        out.append(t)
    return out


def coverage_table(rows: list[Row]):
    t = PlainTable(title="Coverage: instances scored, GT missed in the sources scored, extra detections")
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


def _shown(rows: list[Row], metrics: list[Column]) -> list[int]:
    """The rows a table lists: an AP table only the runs that have AP."""
    return [i for i, r in enumerate(rows) if not (metrics[0].ap and r.ap is None)]


def markdown(title: str, rows: list[Row], metrics: list[Column]) -> str:
    header, values, ranks, marks = table_values(rows, metrics)
    cov = [] if metrics[0].ap else [label for _, label in COVERAGE]
    lines = [f"**{_md(title)}**", "", "| model | " + " | ".join(_md(f"{s} {c.head()}") for s, c in header)
             + "".join(f" | {label}" for label in cov) + " |", "|---|" + "---:|" * (len(header) + len(cov))]
    for i in _shown(rows, metrics):
        cells = [_mark(_fmt(v, c), k, m, "**{}**", "<u>{}</u>")
                 for v, k, m, (_, c) in zip(values[i], ranks[i], marks[i], header, strict=True)]
        lines.append(f"| {_md(rows[i].name)} | " + " | ".join(cells + (coverage(rows[i]) if cov else [])) + " |")
    return "\n".join(lines + ["", _md(FOOTNOTE) + " " + _md(UNITS) + "."]) + "\n"


_TEX = {"\\": "\\textbackslash{}", "^": "\\textasciicircum{}", "~": "\\textasciitilde{}",
        **{c: "\\" + c for c in "&%$#_{}"}}
_TEX_MARKS = {DAGGER: "$^\\dagger$", SUBSET: "$^\\ddagger$", "↓": "$\\downarrow$", "↑": "$\\uparrow$", "–": "--"}
# What compare.tex needs from the document that \input's it.
TEX_PACKAGES = ("booktabs", "graphicx")


def _tex(text: str) -> str:
    return "".join(_TEX_MARKS.get(c, _TEX.get(c, c)) for c in str(text))


def _tex_head(c: Column) -> str:
    """A metric's header on two lines (label; unit and arrow), so that a column is as wide as its numbers."""
    second = f"({c.unit}) {c.arrow}" if c.unit else c.arrow
    return f"\\shortstack{{{_tex(c.label)}\\\\{_tex(second)}}}"


def _caption(title: str) -> str:
    """A LaTeX caption: LaTeX numbers the table itself, so 'Table 1: ' is left out."""
    head, sep, rest = title.partition(": ")
    return rest if sep and head.startswith("Table ") else title


def latex(title: str, rows: list[Row], metrics: list[Column]) -> str:
    """One booktabs table (scaled to the line width with graphicx), sources as column groups."""
    header, values, ranks, marks = table_values(rows, metrics)
    per = len(metrics)
    sources = [s for s, _ in header[::per]]
    cov = [] if metrics[0].ap else [label for _, label in COVERAGE]
    n_cov = len(cov)
    tag = "tab:moca3d-" + "-".join(c.key.replace("_", "").replace("@", "at") for c in metrics).lower()
    out = ["\\begin{table}[t]", "\\centering", f"\\caption{{{_tex(_caption(title))}}}", f"\\label{{{tag}}}",
           "\\resizebox{\\linewidth}{!}{%", "\\begin{tabular}{l" + "r" * (len(header) + n_cov) + "}", "\\toprule",
           " & " + " & ".join(f"\\multicolumn{{{per}}}{{c}}{{{_tex(s)}}}" for s in sources)
           + (f" & \\multicolumn{{{n_cov}}}{{c}}{{coverage}}" if cov else "") + " \\\\",
           " ".join(f"\\cmidrule(lr){{{2 + i * per}-{1 + (i + 1) * per}}}" for i in range(len(sources))),
           "Model & " + " & ".join(_tex_head(c) for _, c in header) + "".join(f" & {label}" for label in cov)
           + " \\\\", "\\midrule"]
    for i in _shown(rows, metrics):
        if rows[i].baseline and i and not rows[i - 1].baseline:
            out.append("\\midrule")
        cells = [_mark(_tex(_fmt(v, c)), k, _tex(m), "\\textbf{{{}}}", "\\underline{{{}}}")
                 for v, k, m, (_, c) in zip(values[i], ranks[i], marks[i], header, strict=True)]
        out.append(f"{_tex(rows[i].name)} & " + " & ".join(cells + (coverage(rows[i]) if cov else [])) + " \\\\")
    out += ["\\bottomrule", "\\end{tabular}}", "\\par\\smallskip{\\footnotesize " + _tex(FOOTNOTE) + " "
            + _tex(UNITS) + ".\\par}", "\\end{table}"]
    return "\n".join(out) + "\n"


def latex_file(rows: list[Row], table_specs: dict) -> str:
    """compare.tex: the tables, after a comment naming the packages the document must load."""
    need = "".join(f"\\usepackage{{{p}}}" for p in TEX_PACKAGES)
    return (f"% moca3d compare: \\input{{compare.tex}} in a document that loads {need}\n"
            + "\n".join(latex(t, rows, m) for t, m in table_specs.items()))


def _csv_cell(value):
    """A spreadsheet formula never starts a text cell: = + - @ (and tab, CR) are prefixed with '."""
    if isinstance(value, str) and value[:1] in ("=", "+", "-", "@", "\t", "\r"):
        try:
            float(value)
            return value
        except ValueError:
            return "'" + value
    return value


def _full(v: float) -> str:
    """Full precision (the shortest text that reads back as the same float); empty for no value."""
    return repr(v) if math.isfinite(v) else ""


def csv_text(rows: list[Row]) -> str:
    """Long form: one line per model and source (and Total) with every table metric at full precision (NHD
    in both forms, the AP columns where the run has them) and counts."""
    cols = [c for _, c in paper_metrics()] + AP_COLUMNS
    lines = []
    for r in rows:
        for label, source in columns(rows):
            block = _block(r, source)
            if block is not None:
                cells = [r.name, printable(r.run), label, int(r.baseline), block.get("n"), block.get("n_missed", 0),
                         r.extra if source is None else "", *[_full(_value(r, source, c)) for c in cols]]
                lines.append([_csv_cell(c) for c in cells])
    header = ["model", "run", "source", "baseline", "n", "n_missed", "n_extra", *(c.key for c in cols)]
    return writers.csv_text(header, lines, line_end="\n")


def html_table(title: str, rows: list[Row], metrics: list[Column]) -> str:
    header, values, ranks, marks = table_values(rows, metrics)
    cov = [] if metrics[0].ap else [label for _, label in COVERAGE]
    head = "".join(f"<th>{html.escape(s)}<br>{html.escape(c.head())}</th>" for s, c in header)
    head += "".join(f"<th>{label}</th>" for label in cov)
    body = "".join(f"<tr><td>{html.escape(rows[i].name)}</td>"
                   + "".join(f"<td class=\"{('', 'best', 'second')[k]}\">{_fmt(v, c)}{m}</td>"
                             for v, k, m, (_, c) in zip(values[i], ranks[i], marks[i], header, strict=True))
                   + "".join(f"<td>{c}</td>" for c in (coverage(rows[i]) if cov else [])) + "</tr>"
                   for i in _shown(rows, metrics))
    return f"<h2>{html.escape(title)}</h2><table><tr><th>model</th>{head}</tr>{body}</table>"


def html_report(rows: list[Row], table_specs: dict) -> str:
    parts = [html_table(title, rows, metrics) for title, metrics in table_specs.items()]
    parts.append(f"<p>{html.escape(FOOTNOTE)} {html.escape(UNITS)}.</p><div class=\"runs\">")
    for r in rows:
        plot = r.run / "plots" / "per_dataset.png"
        img = f"<img src=\"{report.file_data_uri(plot)}\" alt=\"per-dataset plot\">" if plot.is_file() else ""
        parts.append(f"<div><h3>{html.escape(r.name)}</h3>{report.html_summary_table(r.summary)}{img}</div>")
    parts.append("</div>")
    return report.html_page("moca3d compare", "".join(parts))


def run_compare(runs: list[Path], out: Path | None = None, *, baseline: bool = True, overwrite: bool = False,
                labels: list[str] | None = None, cfg: CompareConfig | None = None) -> dict[str, str]:
    """Print the tables; with `out`, write them as Markdown, CSV, LaTeX and HTML. Returns the texts by file name."""
    cfg = cfg or CompareConfig(nhd="mean")
    if cfg.nhd not in ("mean", "sum"):
        raise MocaError(f"compare.nhd is mean or sum, got {cfg.nhd}")
    rows = collect_rows(list(runs), baseline, labels)
    if out is not None and Path(out).exists() and not overwrite and (Path(out).is_file() or any(Path(out).iterdir())):
        raise MocaError(f"{out}: already exists; choose another --out or pass --overwrite")
    specs = tables(cfg.nhd, ap=any(r.ap is not None for r in rows))
    texts = {"compare.md": "\n".join(markdown(t, rows, m) for t, m in specs.items()),
             "compare.tex": latex_file(rows, specs),
             "compare.csv": csv_text(rows),
             "report.html": html_report(rows, specs)}
    for k, (title, metrics) in enumerate(specs.items()):
        for t in rich_tables(title, rows, metrics, last=k == len(specs) - 1):
            print_table(t)
    print_table(coverage_table(rows))
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        for name, text in texts.items():
            write_atomic(out / name, text)
    return texts
