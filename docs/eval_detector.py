"""docs/eval.md's "MoCA3D as a 3D detector" example, regenerated: MoCA3D on a 2D detector's boxes
scored with Omni3D's AP3D on the demo's synthetic test split, beside a GT-perturbed peer.

    python docs/eval_detector.py run [--demo demo_out] [--work .] [--write docs/eval.md]
    python docs/eval_detector.py inputs PREPARED DETECTIONS PEER [--seed 0]

`run` makes the demo's artifacts (`moca3d demo`: synth, prepare, features, a trained checkpoint) in
--demo unless it holds them, then runs the example's commands in --work — `inputs`, `predict
--detections`, `eval --ap` of both, `compare` at 80 columns — printing each with its output; with
--write it puts them, output included, between the markers of that file.

`inputs` writes the stand-ins from the prepared test split: DETECTIONS, a 2D detector's COCO
results (every GT tight box moved by ~4 % of its size, its dataset category, a score that falls
with the move, and one low-score false box per image), and PEER, another 3D detector in the Omni3D
evaluator's format on the same 2D boxes: the GT box, its centre moved 6 % of its distance along the
ray and 3 % across, its edges scaled by 0.85-1.15, turned ~5° (s.d.) about the camera's y axis; a
1 m cube 10 m away on each false box; its category ids contiguous, named by the category_meta.json
beside it, as Cube R-CNN writes them.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np

from moca3d_cli.data.omni3d_predictions import CATEGORY_META, category_meta
from moca3d_cli.geometry.cuboid import TEMPLATE_SIGNS

BEGIN, END = "<!-- eval_detector.py: begin -->", "<!-- eval_detector.py: end -->"


def _split(prepared: Path, split: str = "test"):
    images, anns, names = {}, [], {}
    for f in sorted((prepared / "annotations").glob(f"*_{split}.json")):
        d = json.loads(f.read_text())
        images.update((im["id"], im) for im in d["images"])
        anns += d["annotations"]
        names.update((c["id"], c["name"]) for c in d["categories"])
    return images, anns, names


def _turned(box: np.ndarray, object_to_cam: np.ndarray, rng) -> np.ndarray:
    """The GT box moved, scaled along its own edges (so it stays a cuboid) and turned (module docstring)."""
    centre = box.mean(axis=0)
    yaw = rng.normal(0, np.deg2rad(5))
    c, s = np.cos(yaw), np.sin(yaw)
    turn = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    ray = centre / np.linalg.norm(centre)
    across = np.cross(ray, rng.normal(size=3))
    moved = centre * (1 + rng.normal(0, 0.06)) + np.linalg.norm(centre) * 0.03 * across / np.linalg.norm(across)
    local = (box - centre) @ object_to_cam * rng.uniform(0.85, 1.15, 3)
    return local @ object_to_cam.T @ turn.T + moved


def write_inputs(prepared: Path, detections: Path, peer: Path, seed: int) -> None:
    rng = np.random.default_rng(seed)
    images, anns, names = _split(prepared)
    meta = category_meta(names)
    contiguous = {int(k): v for k, v in meta["thing_dataset_id_to_contiguous_id"].items()}
    dets, entries = [], {}
    for a in anns:
        im = images[a["image_id"]]
        x1, y1, x2, y2 = a["bbox2D_tight"]
        move = rng.normal(0, 0.04, 4) * [x2 - x1, y2 - y1, x2 - x1, y2 - y1]
        x1, y1, x2, y2 = np.array([x1, y1, x2, y2]) + move
        score = float(np.clip(1 - 4 * np.abs(move).max() / max(x2 - x1, y2 - y1), 0.05, 0.99))
        dets.append({"file_name": im["file_path"], "bbox": [x1, y1, x2 - x1, y2 - y1], "score": score,
                     "category_id": a["category_id"]})
        entry = entries.setdefault(im["id"], {"image_id": im["id"], "K": im["K"], "width": im["width"],
                                              "height": im["height"], "instances": []})
        entry["instances"].append({"image_id": im["id"], "category_id": contiguous[a["category_id"]], "score": score,
                                   "bbox": [x1, y1, x2 - x1, y2 - y1],
                                   "bbox3D": _turned(np.array(a["bbox3D_cam"]), np.array(a["R_cam"]), rng).tolist()})
    cube = 0.5 * TEMPLATE_SIGNS                     # a 1 m cube, Omni3D's vertex order
    for im in images.values():                      # a false box per image, both detectors: low score, no object
        w, h = im["width"], im["height"]
        x, y = rng.uniform(0, 0.8) * w, rng.uniform(0, 0.8) * h
        false = {"bbox": [x, y, 0.1 * w, 0.1 * h], "score": 0.1, "category_id": anns[0]["category_id"]}
        dets.append({"file_name": im["file_path"], **false})
        ray = np.linalg.solve(np.array(im["K"]), [x + 0.05 * w, y + 0.05 * h, 1.0])
        entries.setdefault(im["id"], {"image_id": im["id"], "K": im["K"], "width": w, "height": h, "instances": []})
        entries[im["id"]]["instances"].append({"image_id": im["id"], **false, "bbox3D": (cube + 10 * ray).tolist(),
                                               "category_id": contiguous[false["category_id"]]})
    detections.write_text(json.dumps(dets))
    peer.write_text(json.dumps(list(entries.values())))
    (peer.parent / CATEGORY_META).write_text(json.dumps(meta))


def _commands(demo: str) -> list[str]:
    ckpt, backbone = f"{demo}/train/checkpoints/best.safetensors", f"{demo}/dinov3_vit_tiny.pth"
    return [f"python docs/eval_detector.py inputs {demo}/prepared dets.json peer/predictions_omni3d.json",
            f"moca3d predict {demo}/synth --detections dets.json --checkpoint {ckpt} --backbone {backbone} "
            f"--out runs/predict/moca3d_dets --device cpu",
            f"moca3d eval --predictions runs/predict/moca3d_dets/predictions.jsonl --prepared {demo}/prepared "
            f"--out runs/eval/moca3d_dets --ap",
            f"moca3d eval --predictions peer/predictions_omni3d.json --prepared {demo}/prepared "
            f"--out runs/eval/peer --ap",
            "moca3d compare runs/eval/moca3d_dets runs/eval/peer --label MoCA3D+2D --label GT-perturbed "
            "--no-baseline"]


def run(demo: Path, work: Path, write: Path | None) -> None:
    repo = Path(__file__).resolve().parent.parent
    # eval's tables as a 120-column terminal shows them, compare's at 80 (issue 21 item 6)
    env = {**os.environ, "COLUMNS": "120", "TERM": "dumb", "NO_COLOR": "1"}
    if not (demo / "train" / "checkpoints" / "best.safetensors").is_file():
        subprocess.run(["moca3d", "demo", "--out", str(demo)], check=True, env=env)
    work.mkdir(parents=True, exist_ok=True)
    (work / "peer").mkdir(exist_ok=True)
    blocks = ["```console", f"$ moca3d demo --out {demo.name}    # synth, prepare, features, a trained checkpoint"]
    for cmd in _commands(os.path.relpath(demo, work)):
        argv = shlex.split(cmd)
        if argv[0] == "python":
            argv = [sys.executable, str(repo / argv[1]), *argv[2:]]
        columns = "80" if argv[1] == "compare" else env["COLUMNS"]
        done = subprocess.run(argv, cwd=work, env={**env, "COLUMNS": columns}, capture_output=True, text=True)
        out = (done.stdout + done.stderr).rstrip()
        print(f"$ {cmd}\n{out}", flush=True)
        if done.returncode:
            sys.exit(f"{cmd}: exit {done.returncode}")
        blocks += [f"$ {cmd}"] + ([out] if out else [])
    blocks.append("```")
    if write is not None:
        text = write.read_text()
        head, rest = text.split(BEGIN)
        write.write_text(head + BEGIN + "\n" + "\n".join(blocks) + "\n" + END + rest.split(END)[1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="mode", required=True)
    r = sub.add_parser("run")
    r.add_argument("--demo", type=Path, default=Path("demo_out"))
    r.add_argument("--work", type=Path, default=Path("."))
    r.add_argument("--write", type=Path)
    i = sub.add_parser("inputs")
    i.add_argument("prepared", type=Path)
    i.add_argument("detections", type=Path)
    i.add_argument("peer", type=Path)
    i.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.mode == "inputs":
        write_inputs(args.prepared, args.detections, args.peer, args.seed)
    else:
        run(args.demo.absolute(), args.work.absolute(), args.write)


if __name__ == "__main__":
    main()
