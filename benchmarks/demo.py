"""`moca3d demo` as a user runs it: on the machine as it is (quiet) for each of three seeds, and next
to one competing busy process (a `yes > /dev/null` burner this script starts and stops) for the
first seed. Prints each run's wall time, the CPU time the demo used (its process and children,
getrusage), and the test-split metrics from the demo's eval/metrics.json (the final model) and
eval_shipped/metrics.json (the shipped demo model before fine-tuning) against the targets: ≤ 4 min quiet
and ≤ 5 min with one busy competitor on a slow 2-core machine (≤ 2 min quiet on a 2x faster one),
PAG_uv ≤ 0.5× the box-corner baseline's, PAG_d ≤ 12 %, IoU3D ≥ 0.20, on every seed. On a machine
shared with other work the wall times measure the neighbours too; the CPU time does not (much).

    python benchmarks/demo.py [--runs quiet,busy] [--seeds 0,1,2] [--out DIR] [--threads N] [KEY=VALUE ...]

KEY=VALUE are passed to `moca3d demo` (e.g. train.epochs=12 demo.images=800 demo.backbone=random).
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
TARGET_PAG_UV_RATIO = 0.5
TARGET_PAG_D_PCT = 12.0
TARGET_IOU3D = 0.20


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def run_demo(out: Path, busy: bool, overrides: list[str], threads: int | None, seed: int = 0) -> dict:
    """One `moca3d demo` in a subprocess: wall and CPU seconds, the per-stage times and metrics."""
    cmd = [sys.executable, "-m", "moca3d_cli.cli", "demo", "--out", str(out), "--seed", str(seed)] + \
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
    size = metrics["baselines"]["category_size"]["total"]
    shipped = out / "eval_shipped" / "metrics.json"
    before = json.loads(shipped.read_text())["total"] if shipped.is_file() else None
    return {"wall_s": wall, "cpu_s": cpu, "pag_uv": model["pag_uv_px512"], "baseline_pag_uv": base["pag_uv_px512"],
            "pag_d": model["pag_d_pct"], "baseline_pag_d": base["pag_d_pct"], "category_size_pag_d": size["pag_d_pct"],
            "iou3d": model["iou3d"], "baseline_iou3d": base["iou3d"], "n": model["n"],
            "shipped": None if before is None else {k: before[k] for k in ("pag_uv_px512", "pag_d_pct", "iou3d")},
            "stages": run.stdout.strip().splitlines()[-8:]}


def _row(table: Table, name: str, res: dict) -> bool:
    """Add one run's row; True when it meets the metric targets."""
    uv = res["pag_uv"] / res["baseline_pag_uv"]
    ok = uv <= TARGET_PAG_UV_RATIO and res["pag_d"] <= TARGET_PAG_D_PCT and res["iou3d"] >= TARGET_IOU3D
    before = res["shipped"]
    table.add_row(name, f"{res['wall_s']:.0f}", f"{res['cpu_s']:.0f}", f"{res['n']}",
                  f"{res['pag_uv']:.2f} / {res['baseline_pag_uv']:.2f} = {uv:.2f}",
                  f"{res['pag_d']:.1f} ({res['baseline_pag_d']:.0f}, {res['category_size_pag_d']:.1f})",
                  f"{res['iou3d']:.3f}",
                  "" if before is None else f"{before['pag_uv_px512']:.2f} / {before['pag_d_pct']:.1f} / "
                                            f"{before['iou3d']:.3f}", "yes" if ok else "NO")
    return ok


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default="quiet,busy", help="comma-separated: quiet, busy")
    ap.add_argument("--seeds", default="0,1,2", help="comma-separated demo seeds for the quiet runs (busy: the first)")
    ap.add_argument("--out", type=Path, help="folder for the demo's artifacts (default: a temporary one)")
    ap.add_argument("--threads", type=int, help="passed to moca3d demo --threads (default: its automatic choice)")
    ap.add_argument("overrides", nargs="*", help="key=value overrides for moca3d demo")
    args = ap.parse_args()
    root = args.out or Path(tempfile.mkdtemp(prefix="moca3d_demo_bench_"))
    cores = len(os.sched_getaffinity(0))
    seeds = [int(s) for s in args.seeds.split(",")]
    table = Table(title=f"moca3d demo {' '.join(args.overrides)} — {cores} cores, load average "
                        f"{os.getloadavg()[0]:.1f} at start; targets: wall ≤ {TARGETS_S['quiet']:.0f} s quiet, "
                        f"≤ {TARGETS_S['busy']:.0f} s busy (slow 2-core CPU)")
    for col in ("run", "wall s", "CPU s", "test boxes", "PAG_uv px512 / box_corners",
                f"PAG_d % ≤ {TARGET_PAG_D_PCT:g} (box_corners, category_size)", f"IoU3D (≥ {TARGET_IOU3D})",
                "shipped, before: PAG_uv / PAG_d / IoU3D", "targets met"):
        table.add_column(col, justify="left" if col == "run" else "right")
    plan = [(name, seed) for name in args.runs.split(",") for seed in (seeds if name == "quiet" else seeds[:1])]
    met, results = [], {}
    for name, seed in plan:
        log(f"demo, {name}, seed {seed} ...")
        res = run_demo(root / f"{name}_seed{seed}", name == "busy", args.overrides, args.threads, seed)
        log("\n".join(res["stages"]))
        results[f"{name}_seed{seed}"] = {k: v for k, v in res.items() if k != "stages"}
        met.append(_row(table, f"{name}{' (+1 busy process)' if name == 'busy' else ''}, seed {seed}", res))
    print_table(table)
    log(f"metric targets met on {sum(met)} of {len(met)} runs (PAG_uv ≤ {TARGET_PAG_UV_RATIO}× the box-corner "
        f"baseline, PAG_d ≤ {TARGET_PAG_D_PCT:g} %, IoU3D ≥ {TARGET_IOU3D})")
    (root / "demo_bench.json").write_text(json.dumps(results, indent=1))
    log(f"every figure: {root / 'demo_bench.json'}")


if __name__ == "__main__":
    main()
