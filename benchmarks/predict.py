"""`moca3d predict` over a folder: images/s end to end, where an image's time goes, and worst-case memory.

A folder of synthetic images (`moca3d synth`) with their 2D boxes as a detector's COCO results,
the demo's network (recipe `demo`, random weights) and its tiny random DINOv3 (64 wide, 2 blocks,
in the original .pth layout). Each measurement runs in a fresh process: the model loading
(imports included), the real CLI run (`predict FOLDER --detections ...`), then the same work stage
by stage through the components that run calls (read_photo, the backbone pass, the head,
decode/rectify), per image. With the tiny backbone the numbers say what the pipeline around the
network costs; a ViT-L/16 pass (~3-5 s per image on 2 CPU cores) would dominate everything else.

`--against REV` measures this tree (A) and an earlier commit (B, exported with `git archive`, no
git worktree) on the same pictures, each side with the network and backbone its own demo recipe
describes (random weights, seed 0: the demo model of each side's day; `--same-model` runs this
tree's on both, the code's effect alone), one torch thread, A and B interleaved round by round so
that a machine shared with other work slows both alike; it prints wall and CPU time (the process's
user + sys, steadier on a busy machine) and their ratios A / B, issue 22's targets, and the head's
arithmetic floor: its FLOPs per box (torch's FlopCounterMode, elementwise work left out) over this
core's one-thread sgemm rate, what no rewrite of the same network on one thread can beat.

`--worst-case` (this tree) feeds single hostile inputs, each in a fresh process, and prints the
process's peak RSS: a PNG declaring 32000 x 32000, a JPEG declaring 180 MP (past Pillow's bomb
check), a 2 GiB sparse .jpg, and one picture with `--boxes` detections.

    python benchmarks/predict.py [--images 50] [--batch-size 8] [--threads 1] [--overlays]
    python benchmarks/predict.py --against c47bd92 [--rounds 3] [--images 50] [--same-model]
    python benchmarks/predict.py --worst-case [--boxes 5000]
    python benchmarks/predict.py --threads-table [--threads-list 1,2,4] [--images 10] [--rounds 3]

`--threads-table`: `Predictor.batch` over the pictures (their detections, 3 a picture at most) with
`threads=N` for each N, each run in a fresh process, the counts interleaved round by round; it prints
the median wall time, images/s and the ratio to one thread, and the cores free when it started (the
Predictor takes at most the free cores: an OpenMP team on a core another process holds stalls at
every barrier, which made `threads=2` 9x slower than one thread on a loaded 2-core machine).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

# --tree: the checkout whose moca3d_cli this process measures (a --against side), else this one.
_TREE = Path(sys.argv[sys.argv.index("--tree") + 1] if "--tree" in sys.argv else Path(__file__).resolve().parents[1])
sys.path.insert(0, str(_TREE))

import numpy as np  # noqa: E402
import torch  # noqa: E402
from rich.table import Table  # noqa: E402

from moca3d_cli.cli import main as cli  # noqa: E402
from moca3d_cli.console import print_table, set_quiet  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("decode image", "letterbox + normalise", "backbone", "head", "decode/rectify")


def coco_results(synth: Path) -> list[dict]:
    """The synthetic objects' 2D boxes as COCO results (tight box, else the projected one, clipped)."""
    dets = []
    for f in sorted((synth / "Omni3D").glob("Syn*.json")):
        data = json.loads(f.read_text())
        images = {im["id"]: im for im in data["images"]}
        for a in data["annotations"]:
            im = images[a["image_id"]]
            box = a["bbox2D_tight"] if a["bbox2D_tight"][0] >= 0 else a["bbox2D_proj"]
            x1, x2 = np.clip([box[0], box[2]], 0, im["width"])
            y1, y2 = np.clip([box[1], box[3]], 0, im["height"])
            if x2 - x1 > 1 and y2 - y1 > 1:
                dets.append({"file_name": im["file_path"], "bbox": [float(x1), float(y1), float(x2 - x1),
                                                                     float(y2 - y1)],
                             "score": 0.9, "category_id": a["category_id"]})
    return dets


def demo_model():
    """The demo recipe's network (random weights, seed 0) as the tree this process imports defines it, in eval
    mode."""
    from moca3d_cli.model import build_model
    from moca3d_cli.stages.train import load_recipe

    torch.manual_seed(0)
    return build_model(load_recipe("demo", []).model).eval()


def build_models(root: Path) -> None:
    """`demo_model()` and its tiny backbone under `root` (in a --against side's process: its own recipe, the
    demo model of its day)."""
    from moca3d_cli.model import save_checkpoint
    from moca3d_cli.model.random_backbone import make_random_original_checkpoint

    model = demo_model()
    root.mkdir(parents=True, exist_ok=True)
    save_checkpoint(root / "demo_random.safetensors", model, model.config)
    make_random_original_checkpoint(root / "dinov3_tiny.pth", embed_dim=model.config.feature_channels, depth=2,
                                    num_heads=2, patch_size=model.config.patch_size)


def build(root: Path, n_images: int) -> Path:
    """Synthetic pictures, their detections, the demo network and the tiny backbone under `root`."""
    from moca3d_cli.data.synth_scenes import SynthConfig, write_synth

    set_quiet(True)
    try:
        write_synth(SynthConfig(images=n_images, seed=1), root / "synth")
    finally:
        set_quiet(False)
    build_models(root)
    (root / "dets.json").write_text(json.dumps(coco_results(root / "synth")))
    return root


def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def breakdown(root: Path, predictor) -> tuple[dict, int, int]:
    """CPU seconds per stage over all images (one thread: the stage's own work, however busy the machine),
    as the folder run does them (batches of `batch_size`)."""
    from moca3d_cli.data.images import read_photo

    per_file: dict = {}
    for d in json.loads((root / "dets.json").read_text()):
        x, y, w, h = d["bbox"]
        per_file.setdefault(root / "synth" / d["file_name"], []).append([x, y, x + w, y + h])
    paths = sorted(per_file)
    t = dict.fromkeys(STAGES, 0.0)
    for start in range(0, len(paths), predictor.batch_size):
        chunk = paths[start:start + predictor.batch_size]
        marks = [time.process_time()]
        items = [predictor.prepare(read_photo(p), per_file[p], name=str(p), warn=False) for p in chunk]
        marks.append(time.process_time())
        pixels = predictor.pixels(items)
        marks.append(time.process_time())
        feats = predictor.features(pixels)
        marks.append(time.process_time())
        outputs = predictor.heads(items, feats)
        marks.append(time.process_time())
        predictor.decode(items, *outputs)
        marks.append(time.process_time())
        for key, a, b in zip(STAGES, marks[:-1], marks[1:], strict=True):
            t[key] += b - a
    return t, len(paths), sum(len(v) for v in per_file.values())


def measure(root: Path, models: Path, batch_size: int, overlays: bool) -> dict:
    """One fresh process's figures: loading, the CLI folder run, the stage breakdown (this process's tree), on
    `root`'s pictures with `models`' network and backbone."""
    from moca3d_cli.predictor import Predictor

    ckpt, backbone = models / "demo_random.safetensors", models / "dinov3_tiny.pth"
    w0, c0 = _clock()
    predictor = Predictor.from_files(ckpt, backbone, device="cpu", batch_size=batch_size)
    w1, c1 = _clock()
    out = Path(tempfile.mkdtemp(prefix="pred_", dir=root))
    argv = ["predict", str(root / "synth"), "--detections", str(root / "dets.json"), "--checkpoint",
            str(ckpt), "--backbone", str(backbone), "--out", str(out),
            "--device", "cpu", "--batch-size", str(batch_size), "--quiet"] + (["--overlays"] if overlays else [])
    if cli(argv) != 0:
        raise SystemExit("the predict run failed")
    w2, c2 = _clock()
    set_quiet(False)            # the CLI's --quiet stays set for the process
    torch.set_num_threads(1)
    with torch.inference_mode():
        stages, n_images, n_boxes = breakdown(root, predictor)
    return {"load_s": w1 - w0, "load_cpu_s": c1 - c0, "run_s": w2 - w1, "run_cpu_s": c2 - c1,
            "images": n_images, "boxes": n_boxes, "stages_s": stages}


def head_floor(model, root: Path) -> tuple[float, float]:
    """(GFLOP one box costs the head in convolutions, matrix products and attention, as torch counts them,
    averaged over `root`'s boxes (the padding keys each picture's letterbox drops); elementwise work left out,
    so a lower bound), and this core's one-thread sgemm GFLOP per CPU second."""
    from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

    from moca3d_cli.data.images import header_size
    from moca3d_cli.geometry.letterbox import letterbox

    def cpu_sdpa(q, k, v, *_, **__):        # CPU's flash kernel has no formula of torch's own
        return sdpa_flop_count(q, k, v)

    mc = model.config
    grid = mc.input_size // mc.patch_size
    sizes = [header_size(root / "synth" / d["file_name"])[:2] for d in json.loads((root / "dets.json").read_text())]
    flops = {}
    with torch.inference_mode(), FlopCounterMode(display=False, custom_mapping={
            torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: cpu_sdpa}) as counter:
        for size in set(sizes):
            mask = torch.from_numpy(letterbox(*size, mc.input_size).padding_mask())[None]
            context = model.image_context(torch.randn(1, mc.feature_channels, grid, grid), mask)
            before = counter.get_total_flops()
            model.boxes(context, torch.tensor([[0.2, 0.2, 0.6, 0.7]]), torch.tensor([0]), depth_maps=False)
            flops[size] = counter.get_total_flops() - before
    torch.set_num_threads(1)
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    a @ b
    t = time.process_time()
    for _ in range(5):
        a @ b
    rate = 5 * 2 * 2048 ** 3 / (time.process_time() - t) / 1e9
    return statistics.mean(flops[size] for size in sizes) / 1e9, rate


def _export(rev: str) -> Path:
    """`rev`'s files in /tmp (git archive: no worktree, nothing added to the repository)."""
    sha = subprocess.run(["git", "rev-parse", rev], cwd=ROOT, check=True, capture_output=True,
                         text=True).stdout.strip()
    tree = Path(tempfile.gettempdir()) / f"moca3d-bench-{sha[:12]}"
    if not (tree / "moca3d_cli").is_dir():
        tree.mkdir(parents=True, exist_ok=True)
        archive = subprocess.run(["git", "archive", sha], cwd=ROOT, check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    # The recipes are the package `moca3d_cli.pipelines`; an editable install maps it to this checkout's.
    link = tree / "moca3d_cli" / "pipelines"
    if not link.exists():
        link.symlink_to(Path("..") / "pipelines")
    return tree


def _in_tree(tree: Path, flags: list[str]) -> str:
    """This script run in a fresh process on `tree`'s moca3d_cli, one torch thread; -> its stdout."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, __file__, "--tree", str(tree), *flags], capture_output=True, text=True,
                          env=env)
    if done.returncode:
        raise SystemExit(f"{tree}: {' '.join(flags[:2])} failed:\n{done.stderr[-3000:]}")
    return done.stdout


def _side(tree: Path, root: Path, models: Path, args) -> dict:
    flags = ["--measure", str(root), "--models", str(models), "--batch-size", str(args.batch_size)]
    out = _in_tree(tree, flags + (["--overlays"] if args.overlays else []))
    return json.loads(out.strip().splitlines()[-1])


def against(rev: str, args) -> None:
    sides = {"A": ROOT, "B": _export(rev)}
    with tempfile.TemporaryDirectory() as tmp:
        root = build(Path(tmp), args.images)
        models = dict.fromkeys(sides, root)
        if not args.same_model:     # each side its own demo recipe's network, built by its own code
            models = {name: root / f"models_{name}" for name in sides}
            for name, tree in sides.items():
                _in_tree(tree, ["--build-models", str(models[name])])
        runs: dict = {"A": [], "B": []}
        for r in range(args.rounds):
            for name, tree in sides.items():
                runs[name].append(_side(tree, root, models[name], args))
                m = runs[name][-1]
                head_ms = 1000 * m["stages_s"]["head"] / m["images"]
                print(f"round {r + 1} {name}: load {m['load_s']:.2f} s, run {m['run_s']:.2f} s "
                      f"({m['run_cpu_s']:.2f} s CPU), head {head_ms:.1f} CPU ms/image", flush=True)
        gflop, rate = head_floor(demo_model(), root)
        n = runs["A"][0]["images"]
    rows = {"model loading, wall s": lambda m: m["load_s"], "model loading, CPU s": lambda m: m["load_cpu_s"],
            "folder run, images/s (wall)": lambda m: n / m["run_s"],
            "folder run, images per CPU s": lambda m: n / m["run_cpu_s"]}
    rows.update({f"{k}, CPU ms/image": (lambda m, k=k: 1000 * m["stages_s"][k] / n) for k in STAGES})
    table = Table(title=f"predict, {n} images, {runs['A'][0]['boxes']} boxes, batch {args.batch_size}, 1 thread: "
                        f"A = this tree vs B = {rev} ({'both on this tree' if args.same_model else 'each on its own'} "
                        f"demo network), median of {args.rounds} interleaved rounds; load average "
                        f"{os.getloadavg()[0]:.1f}")
    for col in ("measure", "A", "B", "A / B"):
        table.add_column(col, justify="right")
    ratio = {}
    for label, f in rows.items():
        a, b = (statistics.median(f(m) for m in runs[s]) for s in "AB")
        ratio[label] = a / b
        table.add_row(label, f"{a:.2f}", f"{b:.2f}", f"{a / b:.2f}")
    print_table(table)
    load_s = statistics.median(m["load_s"] for m in runs["A"])
    per_image = runs["A"][0]["boxes"] / n
    b_head = statistics.median(1000 * m["stages_s"]["head"] / n for m in runs["B"])
    print(f"the head's arithmetic floor (this tree): {gflop:.3f} GFLOP per box in convolutions, matrix products and "
          f"attention alone, at this core's one-thread sgemm rate {rate:.0f} GFLOP/s = {1000 * gflop / rate:.2f} ms "
          f"per box, "
          f"{1000 * gflop / rate * per_image:.1f} ms per image of {per_image:.2f} boxes; the target B / 3 = "
          f"{b_head / 3:.1f} ms per image")
    print(f"issue 22's targets, A / B: head CPU per image {ratio['head, CPU ms/image']:.2f} (target <= 0.33); "
          f"folder run images/s {ratio['folder run, images/s (wall)']:.2f} (target >= 2; per CPU s "
          f"{ratio['folder run, images per CPU s']:.2f}); model loading {load_s:.2f} s (target <= 2 s)")


_WORST = """
import json, resource, sys, time
sys.path.insert(0, {root!r})
import numpy as np
from moca3d_cli import Predictor
p = Predictor.from_files({ckpt!r}, {backbone!r}, device="cpu", threads=1)
rgb = np.random.default_rng(0).integers(0, 255, (720, 1280, 3), dtype=np.uint8)
rng = np.random.default_rng(1)
xy = rng.uniform(0, 1100, ({n}, 2)) * [1, 0.5]
boxes = np.concatenate([xy, xy + rng.uniform(20, 180, ({n}, 2))], axis=1).clip(0, [1280, 720, 1280, 720])
t = time.perf_counter()
try:
    outcome = "ok: " + str(len({call}))
except Exception as exc:
    outcome = type(exc).__name__ + ": " + str(exc)
print(json.dumps({{"peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "s": time.perf_counter() - t, "outcome": outcome}}))
"""


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def hostile_files(root: Path) -> dict[str, Path]:
    """A 1-bit PNG declaring 32000 x 32000 (~100 KB), a JPEG whose header declares 15000 x 12000
    (past Pillow's bomb check), a 2 GiB sparse .jpg (no disk)."""
    import cv2

    z, row = zlib.compressobj(9), bytes(1 + 4000)
    body = b"".join(z.compress(row) for _ in range(32000)) + z.flush()
    png = root / "declares_32000x32000.png"
    png.write_bytes(b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", 32000, 32000, 1, 0, 0, 0, 0))
                    + _chunk(b"IDAT", body) + _chunk(b"IEND", b""))
    raw = bytearray(cv2.imencode(".jpg", np.full((64, 64, 3), 128, np.uint8))[1].tobytes())
    sof = raw.index(b"\xff\xc0")
    raw[sof + 5:sof + 9] = struct.pack(">HH", 12000, 15000)
    jpeg = root / "declares_15000x12000.jpg"
    jpeg.write_bytes(bytes(raw))
    sparse = root / "sparse_2GiB.jpg"
    with open(sparse, "wb") as f:
        f.truncate(2 << 30)
    return {"png": png, "jpeg": jpeg, "sparse": sparse}


def worst_case(n_boxes: int) -> None:
    """Peak RSS of a fresh process that loads the demo network and predicts one hostile input."""
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        from moca3d_cli.model import build_model, save_checkpoint
        from moca3d_cli.model.random_backbone import make_random_original_checkpoint
        from moca3d_cli.stages.train import load_recipe

        mc = load_recipe("demo", []).model
        ckpt = save_checkpoint(root / "demo.safetensors", build_model(mc).eval(), mc)
        backbone = make_random_original_checkpoint(root / "tiny.pth", embed_dim=mc.feature_channels, depth=2,
                                                   num_heads=2, patch_size=mc.patch_size)
        files = hostile_files(root)
        cases = {"baseline: one box on a 1280x720 array": ("p(rgb, boxes[:1], color='rgb')", 1),
                 "PNG declaring 32000x32000 (125 KB)": (f"p({str(files['png'])!r}, boxes[:1])", 1),
                 "JPEG declaring 15000x12000 = 180 MP": (f"p({str(files['jpeg'])!r}, [[0, 0, 9000, 9000]])", 1),
                 "2 GiB sparse .jpg": (f"p({str(files['sparse'])!r}, boxes[:1])", 1),
                 f"{n_boxes} boxes on one 1280x720 array": ("p(rgb, boxes, color='rgb')", n_boxes)}
        from moca3d_cli.recipe_loader import read_recipe

        limits = read_recipe("demo")[0]["predict"]
        table = Table(title=f"predict's worst single inputs: demo network, tiny backbone, 1 thread, peak RSS of a "
                            f"fresh process (loading included); max_pixels {limits['max_pixels']:,}, max_file_mb "
                            f"{limits['max_file_mb']}, head_memory_mb {limits['head_memory_mb']}")
        for col in ("input", "peak RSS MB", "s", "outcome"):
            table.add_column(col)
        for name, (call, n) in cases.items():
            code = _WORST.format(root=str(ROOT), ckpt=str(ckpt), backbone=str(backbone), n=n, call=call)
            done = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True,
                                  env={**os.environ, "OMP_NUM_THREADS": "1"})
            m = json.loads(done.stdout.strip().splitlines()[-1])
            table.add_row(name, f"{m['peak_mb']:.0f}", f"{m['s']:.1f}", m["outcome"][:110])
            print(f"{name}: peak {m['peak_mb']:.0f} MB, {m['s']:.1f} s, {m['outcome'][:110]}", flush=True)
        print_table(table)


def threads_run(root: Path, threads: int) -> dict:
    """One fresh process: `Predictor.batch` on every picture (3 boxes at most), after one warm-up image."""
    from moca3d_cli.devices import free_cores
    from moca3d_cli.predictor import Predictor

    free = free_cores()
    predictor = Predictor.from_files(root / "demo_random.safetensors", root / "dinov3_tiny.pth", device="cpu",
                                     threads=threads)
    per_file: dict = {}
    for d in json.loads((root / "dets.json").read_text()):
        x, y, w, h = d["bbox"]
        per_file.setdefault(root / "synth" / d["file_name"], []).append([x, y, x + w, y + h])
    paths = sorted(per_file)
    boxes = [per_file[p][:3] for p in paths]
    predictor.batch(paths[:1], boxes[:1])
    w0, c0 = _clock()
    predictor.batch(paths, boxes)
    w1, c1 = _clock()
    return {"threads": predictor.threads, "asked": threads, "free": free, "wall_s": w1 - w0, "cpu_s": c1 - c0,
            "images": len(paths)}


def threads_table(args) -> None:
    counts = [int(v) for v in args.threads_list.split(",")]
    rows: dict = {n: [] for n in counts}
    with tempfile.TemporaryDirectory() as tmp:
        root = build(Path(tmp), args.images)
        for _ in range(args.rounds):
            for n in counts:
                env = {**os.environ, "PYTHONPATH": str(ROOT)}
                env.pop("OMP_NUM_THREADS", None)
                done = subprocess.run([sys.executable, __file__, "--threads-run", str(n), "--models", str(root)],
                                      capture_output=True, text=True, env=env, check=True)
                rows[n].append(json.loads(done.stdout.strip().splitlines()[-1]))
    base = statistics.median(r["wall_s"] for r in rows[counts[0]])
    load = os.getloadavg()[0]
    table = Table(title=f"Predictor.batch: {rows[counts[0]][0]['images']} images, <= 3 boxes each, demo network, "
                        f"tiny backbone, cpu, {os.cpu_count()} cores, load {load:.1f}; median of {args.rounds}")
    for col in ("threads asked", "threads used", "cores free", "wall s", "images/s", f"wall / {counts[0]} thread"):
        table.add_column(col, justify="right")
    for n in counts:
        wall = statistics.median(r["wall_s"] for r in rows[n])
        table.add_row(str(n), "/".join(sorted({str(r["threads"]) for r in rows[n]})),
                      "/".join(sorted({str(r["free"]) for r in rows[n]})), f"{wall:.2f}",
                      f"{rows[n][0]['images'] / wall:.1f}", f"{wall / base:.2f}")
    print_table(table)


def plain(args) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = build(Path(tmp), args.images)
        m = _side(ROOT, root, root, args)
    n = m["images"]
    table = Table(title=f"predict: {n} images, {m['boxes']} boxes, batch {args.batch_size}, 1 torch thread, cpu")
    for col in ("stage", "CPU ms / image", "share"):
        table.add_column(col, justify="right" if col != "stage" else "left")
    total = sum(m["stages_s"].values())
    for name, sec in m["stages_s"].items():
        table.add_row(name, f"{1000 * sec / n:.1f}", f"{100 * sec / total:.0f} %")
    table.add_row("sum of stages", f"{1000 * total / n:.1f}", "100 %")
    print_table(table)
    print(f"model loading in a fresh process: {m['load_s']:.2f} s ({m['load_cpu_s']:.2f} s CPU)")
    print(f"CLI folder run ({n} images{', overlays' if args.overlays else ''}; it loads the models once more): "
          f"{m['run_s']:.2f} s wall = {n / m['run_s']:.2f} images/s, {m['run_cpu_s']:.2f} s CPU")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=50)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--overlays", action="store_true", help="also write overlays in the CLI run")
    ap.add_argument("--against", metavar="REV", help="compare with this git revision (interleaved, 1 thread)")
    ap.add_argument("--rounds", type=int, default=3, help="with --against: A, B rounds")
    ap.add_argument("--worst-case", action="store_true", help="peak memory for single hostile inputs")
    ap.add_argument("--boxes", type=int, default=5000, help="with --worst-case: detections on one picture")
    ap.add_argument("--same-model", action="store_true",
                    help="with --against: both sides run this tree's demo network (the code's effect alone)")
    ap.add_argument("--threads-table", action="store_true", help="Predictor throughput against threads")
    ap.add_argument("--threads-list", default="1,2,4", help="with --threads-table: the thread counts")
    ap.add_argument("--threads-run", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--measure", help=argparse.SUPPRESS)
    ap.add_argument("--models", help=argparse.SUPPRESS)
    ap.add_argument("--build-models", help=argparse.SUPPRESS)
    ap.add_argument("--tree", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.measure:
        torch.set_num_threads(1)
        print(json.dumps(measure(Path(args.measure), Path(args.models), args.batch_size, args.overlays)))
    elif args.threads_run:
        print(json.dumps(threads_run(Path(args.models), args.threads_run)))
    elif args.threads_table:
        threads_table(args)
    elif args.build_models:
        build_models(Path(args.build_models))
    elif args.against:
        against(args.against, args)
    elif args.worst_case:
        worst_case(args.boxes)
    else:
        plain(args)
