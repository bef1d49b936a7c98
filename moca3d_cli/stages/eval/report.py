"""What `moca3d eval` writes besides the numbers' computation: tables, CSV, HDF5, plots, report.html.

Everything here reads the scored instances (`evaluate.Scored`: predicted corners, depths and the
per-instance metric values) and the pooled summaries; nothing here computes a metric.
"""

from __future__ import annotations

import base64
import html
import io
import math
from pathlib import Path

import h5py
import numpy as np

from ... import artifacts
from ...console import PlainTable
from ...data.samples import Samples
from ...metrics import EVAL, METRIC_TABLE, PLOTS, WORST, at_most_key, shown

# Per-instance arrays written to predictions.h5 besides the metrics themselves.
INSTANCE_ARRAYS = ("match_uv", "match_3d", "pred_points_cam", "pred_cuboid_cam", "iou3d_valid")
WORST_SHOWN = 12


def table_columns() -> list[tuple[str, str]]:
    """Columns of the printed and HTML tables (summary key, label): n, then the metrics eval shows, each
    followed by the rates at most a threshold that its entry shows."""
    out = [("n", "n")]
    for m in shown(EVAL):
        out += [(m.key, m.column()), *[(at_most_key(m.key, t), f"{m.label}\n≤{t:g}") for t in m.table_at_most]]
    return out


def json_safe(obj):
    """NaN and infinity (a source with no valid value) as null: metrics.json stays strict JSON."""
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [json_safe(v) for v in obj]
    return None if isinstance(obj, float) and not math.isfinite(obj) else obj


def blocks(summary: dict) -> list[tuple[str, dict]]:
    return list(summary["datasets"].items()) + [("TOTAL", summary["total"])]


def _cell(block: dict, key: str) -> str:
    value = block.get(key)
    if key in ("n", "n_missed"):
        return str(value)
    if value is None or not math.isfinite(value):
        # every instance's value left out by the documented rule: say so, where a 0 or a dash would mislead
        dropped = block.get("n", 0) and block.get("n_invalid", {}).get(key) == block.get("n")
        return "n/a (all dropped)" if dropped else "–"
    return f"{value:.4g}"


def _extra_columns(summary: dict) -> list[tuple[str, str]]:
    """n_missed / n_invalid columns, shown only where some source has any (they are 0 for most runs)."""
    extra = []
    if any(b.get("n_missed", 0) for _, b in blocks(summary)):
        extra.append(("n_missed", "missed"))
    if any(v for _, b in blocks(summary) for k, v in b["n_invalid"].items() if k != "iou3d"):
        extra.append(("n_invalid", "invalid"))
    return extra


def _invalid_cell(block: dict) -> str:
    return str(max(v for k, v in block["n_invalid"].items() if k != "iou3d"))


def table(title: str, summary: dict):
    out = PlainTable(title=title)
    heads = table_columns() + _extra_columns(summary)
    out.add_column("dataset", overflow="fold")
    for _, label in heads:
        out.add_column(label, justify="right", overflow="fold")
    for name, block in blocks(summary):
        out.add_row(name, *[_invalid_cell(block) if k == "n_invalid" else _cell(block, k) for k, _ in heads],
                    style="bold" if name == "TOTAL" else None)
    return out


def render(tables) -> str:
    from rich.console import Console

    buf = io.StringIO()
    con = Console(file=buf, width=150, color_system=None, highlight=False)
    for t in tables:
        con.print(t)
    return buf.getvalue()


def write_csv(path: Path, summaries: dict) -> None:
    """One row per predictor and dataset (+ TOTAL); `n_invalid` flattened to `n_invalid_<metric>`."""
    rows = []
    for predictor, summary in summaries.items():
        for name, block in blocks(summary):
            flat = {k: v for k, v in block.items() if k != "n_invalid"}
            flat.update({f"n_invalid_{k}": v for k, v in block["n_invalid"].items()})
            rows.append({"predictor": predictor, "dataset": name, **flat})
    artifacts.write_csv(path, list(rows[0]), rows)


def gt_corners_px512(samples: Samples) -> np.ndarray:
    return samples.corners_norm.astype(np.float64) * samples.letterbox_px


def write_h5(path: Path, samples: Samples, scored: dict) -> None:
    with h5py.File(path, "w") as f:
        f.create_dataset("ann_id", data=samples.ann_id)
        f.create_dataset("dataset", data=samples.dataset.astype(object), dtype=h5py.string_dtype("utf-8"))
        f.create_dataset("gt_corners_px512", data=gt_corners_px512(samples))
        f.create_dataset("gt_depth_m", data=samples.depth_m.astype(np.float64))
        f.create_dataset("gt_bbox3d_cam", data=samples.bbox3d_cam.astype(np.float64))
        for name, s in scored.items():
            g = f.create_group(name)
            g.create_dataset("pred_corners_px512", data=s.pred_uv_px512)
            g.create_dataset("pred_depth_m", data=s.pred_depth_m)
            for key in (*METRIC_TABLE, *INSTANCE_ARRAYS):
                g.create_dataset(key, data=s.values[key])
            g.create_dataset("iou3d_invalid_reason", data=s.values["iou3d_invalid_reason"].astype(object),
                             dtype=h5py.string_dtype("utf-8"))


def _histograms(path: Path, scored: dict) -> None:
    import matplotlib.pyplot as plt

    metrics = shown(PLOTS)
    rows = math.ceil(len(metrics) / 2)
    fig, axes = plt.subplots(rows, 2, figsize=(10, 3.5 * rows), squeeze=False)
    for ax in axes.ravel()[len(metrics):]:
        ax.set_visible(False)
    for ax, m in zip(axes.ravel(), metrics, strict=False):
        values = {name: s.values[m.key][np.isfinite(s.values[m.key])] for name, s in scored.items()}
        # one range for all predictors (the 99th percentile of the largest), so the bars compare
        hi = m.bound if m.bound is not None else max([np.percentile(v, 99) for v in values.values() if v.size]
                                                      + [1e-9])
        for name, v in values.items():
            ax.hist(np.clip(v, 0, hi), bins=50, range=(0, hi), alpha=0.6, label=name)
        ax.set_xlabel(m.axis())
        ax.set_ylabel("instances")
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _per_dataset(path: Path, summaries: dict) -> None:
    import matplotlib.pyplot as plt

    names = list(next(iter(summaries.values()))["datasets"]) + ["TOTAL"]
    metrics = shown(PLOTS)
    fig, axes = plt.subplots(1, len(metrics), figsize=(4 * len(metrics), 4), squeeze=False)
    width = 0.8 / len(summaries)
    for ax, m in zip(axes[0], metrics, strict=True):
        for i, (pred, summary) in enumerate(summaries.items()):
            bars = [summary["datasets"][n] if n != "TOTAL" else summary["total"] for n in names]
            ax.bar(np.arange(len(names)) + i * width, [b[m.key] for b in bars], width, label=pred)
        ax.set_xticks(np.arange(len(names)) + width * (len(summaries) - 1) / 2, names, rotation=30, ha="right")
        ax.set_title(m.axis())
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plots(directory: Path, scored: dict, summaries: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    directory.mkdir()
    _histograms(directory / "error_histograms.png", scored)
    _per_dataset(directory / "per_dataset.png", summaries)


# ---- report.html ------------------------------------------------------------------------------

_CSS = ("body{font-family:sans-serif;margin:1.5em;color:#222}table{border-collapse:collapse;margin:.5em 0 1.5em}"
        "td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#eee}"
        "td:first-child,th:first-child{text-align:left}.total{font-weight:bold}"
        "figure{display:inline-block;margin:4px;font-size:11px;vertical-align:top}img{max-width:100%}"
        ".best{font-weight:bold}.second{text-decoration:underline}.runs{display:flex;gap:2em;flex-wrap:wrap}")


def png_data_uri(image_rgb: np.ndarray) -> str:
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2BGR))
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def file_data_uri(path: Path) -> str:
    return "data:image/png;base64," + base64.b64encode(Path(path).read_bytes()).decode("ascii")


def html_summary_table(summary: dict) -> str:
    heads = table_columns() + _extra_columns(summary)
    head = "".join(f"<th>{html.escape(label.replace(chr(10), ' '))}</th>" for _, label in heads)
    body = []
    for name, block in blocks(summary):
        cells = "".join(f"<td>{_invalid_cell(block) if k == 'n_invalid' else _cell(block, k)}</td>" for k, _ in heads)
        row_class = ' class="total"' if name == "TOTAL" else ""
        body.append(f"<tr{row_class}><td>{html.escape(name)}</td>{cells}</tr>")
    return f"<table><tr><th>dataset</th>{head}</tr>{''.join(body)}</table>"


def html_page(title: str, body: str) -> str:
    return (f"<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>{html.escape(title)}</title>"
            f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>{body}</body></html>\n")


def _crop(image: np.ndarray, points_px: np.ndarray, max_side: int = 320) -> np.ndarray:
    import cv2

    h, w = image.shape[:2]
    pts = points_px[np.isfinite(points_px).all(axis=1)]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    margin = 0.15 * (hi - lo).max() + 8
    x1, y1 = (max(0, int(v)) for v in lo - margin)
    x2, y2 = int(min(w, hi[0] + margin)), int(min(h, hi[1] + margin))
    crop = image[y1:max(y2, y1 + 1), x1:max(x2, x1 + 1)] if x2 > x1 and y2 > y1 else image
    scale = max_side / max(crop.shape[:2])
    return cv2.resize(crop, (max(1, int(crop.shape[1] * scale)), max(1, int(crop.shape[0] * scale))),
                      interpolation=cv2.INTER_AREA) if scale < 1 else crop


def overlay(samples: Samples, row: int, scored_one, i: int) -> np.ndarray:
    """Instance `i` (row `row` of samples): GT cuboid dashed, the prediction's cuboid solid, both
    boxes' corners numbered (GT in canonical order, the prediction in its own), cropped around them."""
    from ...data.images import load_image_rgb
    from ...draw import draw_corner_labels, draw_wireframe
    from ...errors import MocaError
    from ...geometry import project

    lb = samples.letterbox[row].astype(np.float64)
    K = samples.K[row].astype(np.float64)
    try:
        image = load_image_rgb(samples.image_path(row))
    except MocaError:                   # images not at hand: draw on grey, the geometry still shows
        image = np.full((int(samples.height[samples.image_index[row]]), int(samples.width[samples.image_index[row]]),
                         3), 90, np.uint8)
    gt_uv = project(samples.bbox3d_cam[row:row + 1].astype(np.float64), K[None])[0]
    cuboid = scored_one.values["pred_cuboid_cam"][i]
    pred_uv = (project(cuboid[None], K[None])[0] if np.isfinite(cuboid).all() and (cuboid[:, 2] > 0).all()
               else np.full((8, 2), np.nan))
    corners_uv = (scored_one.pred_uv_px512[i] - lb[1:3]) / lb[0]
    gt_canonical = (samples.corners_norm[row].astype(np.float64) * samples.letterbox_px - lb[1:3]) / lb[0]
    draw_wireframe(image, gt_uv, (80, 230, 100), dashed=True)
    if np.isfinite(pred_uv).all():
        draw_wireframe(image, pred_uv, (255, 70, 70), dashed=False)
    draw_corner_labels(image, gt_canonical, (80, 230, 100))
    if np.isfinite(corners_uv).all() and np.abs(corners_uv).max() < 1e6:
        draw_corner_labels(image, corners_uv, (255, 70, 70))
    shown = np.concatenate([gt_uv, gt_canonical] + ([corners_uv] if np.abs(np.nan_to_num(corners_uv)).max() < 1e6
                                                    else []))
    return _crop(image, shown)


def _worst_figures(samples: Samples, rows: np.ndarray, scored_one, key: str, largest: bool) -> str:
    v = np.asarray(scored_one.values[key], dtype=np.float64)[rows]
    order = np.argsort(np.where(np.isfinite(v), -v if largest else v, -np.inf if largest else np.inf),
                       kind="stable")
    figures = []
    for i in rows[order[:WORST_SHOWN]]:
        caption = f"ann {int(samples.ann_id[i])}: " + ", ".join(
            f"{m.label} {scored_one.values[m.key][i]:.3g}" + (f" {m.unit}" if m.unit else "") for m in shown(WORST))
        figures.append(f"<figure><img src=\"{png_data_uri(overlay(samples, i, scored_one, i))}\" alt=\"ann "
                       f"{int(samples.ann_id[i])}\"><figcaption>{html.escape(caption)}</figcaption></figure>")
    return "".join(figures)


def report_body(title: str, samples: Samples, scored: dict, summaries: dict, plot_dir: Path, predictor: str) -> str:
    parts = [f"<h2>{html.escape(name)}</h2>{html_summary_table(summary)}" for name, summary in summaries.items()]
    parts.append("<h2>plots</h2>" + "".join(f"<figure><img src=\"{file_data_uri(p)}\" alt=\"{p.stem}\"></figure>"
                                             for p in sorted(plot_dir.glob("*.png"))))
    parts.append(f"<h2>worst instances of {html.escape(predictor)}</h2><p>GT dashed green, prediction solid red; "
                 "GT corners numbered in canonical order, predicted corners in the prediction's own order.</p>")
    for source in sorted(set(samples.dataset.tolist())):
        rows = np.flatnonzero(samples.dataset == source)
        parts += [f"<h3>{html.escape(source)}: {WORST_SHOWN} worst by {html.escape(m.label)}</h3>"
                  + _worst_figures(samples, rows, scored[predictor], m.key, largest=not m.higher_is_better)
                  for m in shown(WORST)]
    return "".join(parts)


def write_report(path: Path, title: str, samples: Samples, scored: dict, summaries: dict, plot_dir: Path,
                 predictor: str) -> None:
    artifacts.write_atomic(path, html_page(title, report_body(title, samples, scored, summaries, plot_dir, predictor)))
