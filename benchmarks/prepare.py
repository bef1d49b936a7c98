"""Throughput of `moca3d prepare` on a large synthetic Omni3D file.

    taskset -c 1 python benchmarks/prepare.py [--annotations 62000] [--per-image 10] [--repeat 3]

Builds one Omni3D-format JSON with every field Omni3D has (random cuboids in front of varied
cameras, a share failing the filters), then runs the prepare stage on it in a child process and
prints annotations/s per phase (parse + validate, filter + project + order + targets, write), in
wall-clock and in CPU time (the latter is what one core costs when the machine is shared), with the
child's peak resident memory; then runs `moca3d prepare` as a user does, `--repeat` times, and
prints the best process start to exit (interpreter start, imports, input checksum, freeing, exit).
Targets: >= 30,000 annotations/s process start to exit and >= 300,000/s for the vectorised phase
on one core.

The images exist (empty files: prepare only looks them up) behind a symlinked source folder, as in
Omni3D's own `datasets/` set-up, so the per-image check (`data/paths.py image_file_faults`) is measured
on the path users have: the table shows it, and prepare as a whole, against the JSON parse-only floor
(reading the file and `orjson.loads`, in the same process), for symlinks followed (the default) and
confined (`prepare.confine_symlinks=true`). Target: prepare (parse to written artifact) <= 2x that floor.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import orjson

CAMERAS = ((1242, 375, 721.5), (1600, 900, 1266.4), (640, 480, 518.9), (730, 530, 529.5), (480, 640, 590.0),
           (1440, 1920, 1708.0))


def build(path: Path, n_ann: int, per_image: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    n_img = -(-n_ann // per_image)
    cam = rng.integers(len(CAMERAS), size=n_img)
    wh_f = np.array(CAMERAS)[cam]
    images = []
    for i, (w, h, f) in enumerate(wh_f.tolist()):
        K = [[f, 0.0, w / 2], [0.0, f, h / 2], [0.0, 0.0, 1.0]]
        images.append({"id": i, "dataset_id": 1, "width": int(w), "height": int(h),
                       "file_path": f"Bench/images/{i:07d}.jpg", "K": K, "src_90_rotate": 0, "src_flagged": False})
    img = np.arange(n_ann) // per_image
    W, H, F = wh_f[img, 0], wh_f[img, 1], wh_f[img, 2]
    z = rng.uniform(2, 40, n_ann)
    u, v = rng.uniform(-0.1, 1.1, n_ann) * W, rng.uniform(0.2, 0.9, n_ann) * H
    center = np.stack([(u - W / 2) * z / F, (v - H / 2) * z / F, z], axis=1)
    dims = rng.uniform(0.3, 4.0, (n_ann, 3))
    yaw = rng.uniform(-np.pi, np.pi, n_ann)
    c, s = np.cos(yaw), np.sin(yaw)
    zeros, ones = np.zeros(n_ann), np.ones(n_ann)
    R = np.stack([np.stack([c, zeros, s], 1), np.stack([zeros, ones, zeros], 1), np.stack([-s, zeros, c], 1)], 1)
    unit = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                     [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]]) / 2
    local = unit[None] * dims[:, None, [2, 1, 0]]
    corners = np.einsum("nij,nkj->nki", R, local) + center[:, None]
    uv = corners[..., :2] * F[:, None, None] / corners[..., 2:] + np.stack([W, H], 1)[:, None] / 2
    proj = np.concatenate([uv.min(1), uv.max(1)], axis=1)
    tight = np.clip(proj, 0, None)
    tight[rng.random(n_ann) < 0.1] = -1
    cols = {
        "bbox3D_cam": corners.tolist(), "center_cam": center.tolist(), "dimensions": dims.tolist(),
        "R_cam": R.tolist(), "bbox2D_tight": tight.tolist(), "bbox2D_proj": proj.tolist(),
        "bbox2D_trunc": tight.tolist(), "visibility": rng.uniform(0, 1, n_ann).tolist(),
        "truncation": rng.uniform(0, 1, n_ann).tolist(), "lidar_pts": rng.integers(-1, 500, n_ann).tolist(),
        "segmentation_pts": rng.integers(-1, 5000, n_ann).tolist(), "depth_error": rng.uniform(-1, 1, n_ann).tolist(),
    }
    names = np.array(["car", "chair", "table", "pedestrian", "dontcare"])[rng.integers(5, size=n_ann)].tolist()
    anns = []
    for i in range(n_ann):
        a = {"id": i + 1, "image_id": int(img[i]), "category_name": names[i], "category_id": 0, "valid3D": True,
             "behind_camera": False}
        for k, col in cols.items():
            a[k] = col[i]
        anns.append(a)
    data = {"info": {"id": "bench", "source": 1, "name": "Bench", "split": "train", "version": "1", "url": ""},
            "images": images, "categories": [{"id": 0, "name": "car", "supercategory": ""}], "annotations": anns}
    path.write_bytes(orjson.dumps(data))


def link_images(json_path: Path, n_img: int) -> Path:
    """Empty image files in data/Bench/images, reached through datasets/Bench -> data/Bench: the images root."""
    real = json_path.parent / "data" / "Bench" / "images"
    real.mkdir(parents=True)
    for i in range(n_img):
        (real / f"{i:07d}.jpg").touch()
    root = json_path.parent / "datasets"
    root.mkdir()
    (root / "Bench").symlink_to(real.parent, target_is_directory=True)
    return root


def _best(fn, repeat: int = 3) -> float:
    """Best CPU seconds of `fn` (this process's CPU time: on a shared machine wall time measures the others)."""
    times = []
    for _ in range(repeat):
        c = time.process_time()
        fn()
        times.append(time.process_time() - c)
    return min(times)


def floor_and_checks(json_path: str, root: Path) -> dict:
    """Best-of-3 CPU seconds of the parse-only floor and of the per-image check, followed and confined."""
    import gc

    from moca3d_cli.data.paths import image_file_faults

    gc.disable()      # as prepare parses (no_gc): a collection over millions of objects is not parsing
    floor = _best(lambda: orjson.loads(Path(json_path).read_bytes()))
    gc.enable()
    paths = [i["file_path"] for i in orjson.loads(Path(json_path).read_bytes())["images"]]
    follow = _best(lambda: image_file_faults(root, paths))
    confine = _best(lambda: image_file_faults(root, paths, confine_symlinks=True))
    assert not image_file_faults(root, paths)["image_outside_root"].any()
    return {"floor": floor, "check_follow": follow, "check_confine": confine}


def child(json_path: str, out: str) -> None:
    from moca3d_cli.config.data import PrepareConfig
    from moca3d_cli.config.model import MoCA3DConfig
    from moca3d_cli.console import set_quiet
    from moca3d_cli.recipe_loader import load_sections
    from moca3d_cli.stages.prepare import run_prepare

    set_quiet(True)
    # the paper's filters without SAM2 completion: this measures prepare itself
    sections = load_sections("omni3d_paper", ["prepare.box_fill=none"],
                             {"prepare": PrepareConfig, "model": MoCA3DConfig})
    cfg, letterbox_px = sections["prepare"], sections["model"].input_size
    root = Path(json_path).parent / "datasets"
    measured = floor_and_checks(json_path, root)
    t0, c0 = time.perf_counter(), time.process_time()
    # the time includes freeing the parsed JSON
    result = run_prepare(cfg, [json_path], root, out, letterbox_px=letterbox_px)
    total, total_cpu = time.perf_counter() - t0, time.process_time() - c0
    print(json.dumps({"timings": result.timings_s, "cpu": result.cpu_s, "total": total, "total_cpu": total_cpu,
                      "kept": result.report["total"]["kept"], **measured,
                      "annotations": result.report["total"]["annotations"]}))


def end_to_end(src: Path, out: Path, env: dict) -> tuple[float, float]:
    """Wall and CPU seconds (user + sys) of one `moca3d prepare` process, start to exit."""
    src.with_name(src.name + ".sha256").unlink(missing_ok=True)     # the input checksum is part of a first run
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "moca3d_cli.cli", "--quiet", "prepare", "--omni3d", str(src),
                           "--images-root", str(src.parent / "datasets"), "--out", str(out), "--box-fill", "none"],
                          capture_output=True, text=True,
                          env=env)
    wall = time.perf_counter() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode:
        sys.exit(proc.stderr)
    shutil.rmtree(out)
    return wall, (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--annotations", type=int, default=62_000)
    ap.add_argument("--per-image", type=int, default=10)
    ap.add_argument("--repeat", type=int, default=3, help="process start-to-exit runs; the best is printed")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "Bench_train.json"
        t = time.perf_counter()
        build(src, args.annotations, args.per_image)
        link_images(src, -(-args.annotations // args.per_image))
        print(f"built {args.annotations} annotations ({src.stat().st_size / 1e6:.0f} MB JSON) in "
              f"{time.perf_counter() - t:.1f}s", flush=True)
        env = dict(os.environ, PYTHONHASHSEED="0")
        proc = subprocess.run([sys.executable, __file__, "--child", str(src), str(Path(tmp) / "prepared")],
                              capture_output=True, text=True, env=env)
        if proc.returncode:
            sys.exit(proc.stderr)
        res = json.loads(proc.stdout.strip().splitlines()[-1])
        out_bytes = sum(p.stat().st_size for p in (Path(tmp) / "prepared").rglob("*") if p.is_file())
        peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        runs = [end_to_end(src, Path(tmp) / f"cli{i}", env) for i in range(args.repeat)]
    n = res["annotations"]
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"moca3d prepare: {n:,} annotations, {res['kept']:,} kept, output {out_bytes / 1e6:.0f} MB")
    for col in ("phase", "wall s", "annotations/s (wall)", "CPU s", "annotations/s (CPU)"):
        table.add_column(col, justify="right" if col != "phase" else "left")
    wall, cpu = res["timings"], res["cpu"]
    phases = [("parse + validate + index", "parse"), ("filter + project + order + targets", "process"),
              ("write (JSON + samples.h5 + manifest)", "write")]
    for name, key in phases:
        table.add_row(name, f"{wall[key]:.2f}", f"{n / wall[key]:,.0f}", f"{cpu[key]:.2f}", f"{n / cpu[key]:,.0f}")
    cpu_total = res["total_cpu"]
    table.add_row("end to end (incl. freeing the parsed JSON)", f"{res['total']:.2f}", f"{n / res['total']:,.0f}",
                  f"{cpu_total:.2f}", f"{n / cpu_total:,.0f}")
    wall_best, cpu_best = min(w for w, _ in runs), min(c for _, c in runs)
    table.add_row(f"moca3d prepare, process start to exit (best of {len(runs)})", f"{wall_best:.2f}",
                  f"{n / wall_best:,.0f}", f"{cpu_best:.2f}", f"{n / cpu_best:,.0f}")
    # in CPU seconds: the floor and the check are measured in the same process as prepare's phases
    floor = res["floor"]
    table.add_row("JSON parse-only floor (read + orjson.loads, best of 3)", "", "", f"{floor:.2f}", f"{n / floor:,.0f}")
    for name, key in (("per-image check, symlinks followed (default)", "check_follow"),
                      ("per-image check, prepare.confine_symlinks=true", "check_confine")):
        table.add_row(f"{name}: {res[key] / floor:.2f}x the floor", "", "", f"{res[key]:.3f}", "")
    in_process = cpu["parse"] + cpu["process"] + cpu["write"]
    table.add_row(f"prepare, parse to written artifact: {in_process / floor:.2f}x the floor, "
                  f"{in_process / cpu['parse']:.2f}x its own parse + validate phase (target <= 2x)",
                  "", "", f"{in_process:.2f}", f"{n / in_process:,.0f}")
    table.add_row("peak memory (RSS)", f"{peak_mb:,.0f} MB", "", "", "")
    Console().print(table)
    print(f"process start to exit: {n / wall_best:,.0f} annotations/s wall ({wall_best:.2f} s), "
          f"{n / cpu_best:,.0f}/s CPU ({cpu_best:.2f} s); all runs wall "
          + ", ".join(f"{w:.2f}" for w, _ in runs) + f" s; load average {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
