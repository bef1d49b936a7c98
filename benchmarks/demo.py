"""`moca3d demo` as a user runs it, twice: on the machine as it is, and next to one competing busy
process (a `yes > /dev/null` burner this script starts and stops). Prints both wall times, the CPU
time the demo used (its process and children, getrusage), and the test-split PAG_uv against the
box-corner baseline and IoU3D from the demo's eval/metrics.json, with the targets of issue 17:
≤ 4 min quiet and ≤ 5 min with one busy competitor on a 2-core machine, PAG_uv ≤ 0.6× the
baseline, IoU3D ≥ 0.15. On a machine shared with other work the wall times measure the neighbours
too; the CPU time does not (much).

    python benchmarks/demo.py [--runs quiet,busy] [--out DIR] [--threads N] [KEY=VALUE ...]

KEY=VALUE are passed to `moca3d demo` (e.g. train.epochs=12 demo.images=800 model.d_model=96).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.table import Table

from moca3d_cli.console import log, print_table

TARGETS_S = {"quiet": 240.0, "busy": 300.0}
TARGET_PAG_RATIO = 0.6
TARGET_IOU3D = 0.15


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_demo(out: Path, busy: bool, overrides: list[str], threads: int | None) -> dict:
    """One `moca3d demo` in a subprocess: wall and CPU seconds, the per-stage times and metrics."""
    cmd = [sys.executable, "-m", "moca3d_cli.cli", "demo", "--out", str(out)] + \
        (["--threads", str(threads)] if threads else []) + overrides
    burner = subprocess.Popen(["yes"], stdout=subprocess.DEVNULL) if busy else None
    try:
        cpu0, t0 = _children_cpu_s(), time.perf_counter()
        run = subprocess.run(cmd, capture_output=True, text=True)
        wall, cpu = time.perf_counter() - t0, _children_cpu_s() - cpu0
    finally:
        if burner is not None:
            burner.kill()
            burner.wait()
    if run.returncode != 0:
        raise SystemExit(f"moca3d demo failed ({run.returncode}):\n{run.stdout[-3000:]}\n{run.stderr[-3000:]}")
    metrics = json.loads((out / "eval" / "metrics.json").read_text())
    model, base = metrics["total"], metrics["baseline"]["total"]
    return {"wall_s": wall, "cpu_s": cpu, "pag_uv": model["pag_uv_px512"], "baseline_pag_uv": base["pag_uv_px512"],
            "iou3d": model["iou3d"], "baseline_iou3d": base["iou3d"], "n": model["n"],
            "stages": run.stdout.strip().splitlines()[-8:]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="quiet,busy", help="comma-separated: quiet, busy")
    ap.add_argument("--out", type=Path, help="folder for the demo's artifacts (default: a temporary one)")
    ap.add_argument("--threads", type=int, help="passed to moca3d demo --threads (default: its automatic choice)")
    ap.add_argument("overrides", nargs="*", help="key=value overrides for moca3d demo")
    args = ap.parse_args()
    root = args.out or Path(tempfile.mkdtemp(prefix="moca3d_demo_bench_"))
    cores = len(os.sched_getaffinity(0))
    table = Table(title=f"moca3d demo {' '.join(args.overrides)} — {cores} cores, load average "
                        f"{os.getloadavg()[0]:.1f} at start")
    for col in ("run", "wall s", "target s", "CPU s", "PAG_uv px512", "baseline", "ratio (≤ 0.6)", "IoU3D (≥ 0.15)"):
        table.add_column(col, justify="left" if col == "run" else "right")
    for name in args.runs.split(","):
        log(f"demo, {name} ...")
        res = run_demo(root / name, name == "busy", args.overrides, args.threads)
        log("\n".join(res["stages"]))
        ratio = res["pag_uv"] / res["baseline_pag_uv"]
        table.add_row(name + (" (+1 busy process)" if name == "busy" else ""), f"{res['wall_s']:.0f}",
                      f"{TARGETS_S[name]:.0f}", f"{res['cpu_s']:.0f}", f"{res['pag_uv']:.2f}",
                      f"{res['baseline_pag_uv']:.2f}", f"{ratio:.2f}", f"{res['iou3d']:.3f}")
    print_table(table)


if __name__ == "__main__":
    main()
