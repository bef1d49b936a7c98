"""`moca3d predict` over folders and videos with a detector's COCO results, and the Predictor API behind it:
batched passes give the single-image answers, the models load once, a killed run resumes, bad pictures
are skipped by name, and the JSON is strict."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from recipes import model_config

from moca3d_cli import Predictor
from moca3d_cli.artifacts import chain, read_manifest
from moca3d_cli.cli import main
from moca3d_cli.console import set_quiet
from moca3d_cli.data.synth_scenes import SynthConfig, write_synth
from moca3d_cli.model import build_model, save_checkpoint
from moca3d_cli.model.random_backbone import make_random_original_checkpoint

ROOT = Path(__file__).resolve().parents[1]
CHANNELS = 32
N_IMAGES = 50


def tiny_checkpoint(path: Path, channels: int = CHANNELS, seed: int = 0, nan: bool = False) -> Path:
    cfg = model_config(feature_channels=channels, d_model=32, nhead=2, encoder_layers=1, decoder_layers=1,
                       dim_feedforward=64)
    torch.manual_seed(seed)
    model = build_model(cfg).eval()
    if nan:
        with torch.no_grad():
            for p in model.parameters():
                p.fill_(float("nan"))
    return save_checkpoint(path, model, cfg)


def coco_results(synth: Path) -> list[dict]:
    """What a 2D detector would export for the synthetic images: their boxes as COCO results, by file name."""
    dets = []
    for f in sorted((synth / "Omni3D").glob("Syn*.json")):
        data = json.loads(f.read_text())
        images = {im["id"]: im for im in data["images"]}
        files = {i: im["file_path"] for i, im in images.items()}
        for a in data["annotations"]:
            box = a["bbox2D_tight"] if a["bbox2D_tight"][0] >= 0 else a["bbox2D_proj"]
            w, h = images[a["image_id"]]["width"], images[a["image_id"]]["height"]
            # Detectors overshoot the border a little; what lies outside the picture is no detection.
            x1, x2 = (float(v) for v in np.clip([box[0], box[2]], -0.5, w + 0.5))
            y1, y2 = (float(v) for v in np.clip([box[1], box[3]], -0.5, h + 0.5))
            if min(x2, w) - max(x1, 0) <= 1 or min(y2, h) - max(y1, 0) <= 1:
                continue
            dets.append({"file_name": files[a["image_id"]], "bbox": [x1, y1, x2 - x1, y2 - y1],
                         "score": round(0.5 + 0.5 * ((a["id"] * 37) % 100) / 100, 3),
                         "category_id": a["category_id"]})
    return dets


@pytest.fixture(scope="module")
def folder(tmp_path_factory, one_thread):
    root = tmp_path_factory.mktemp("many")
    set_quiet(True)
    try:
        write_synth(SynthConfig(images=N_IMAGES, seed=1), root / "synth")
    finally:
        set_quiet(False)
    backbone = make_random_original_checkpoint(root / "dinov3_tiny.pth", embed_dim=CHANNELS, depth=1, num_heads=2)
    checkpoint = tiny_checkpoint(root / "tiny.safetensors")
    dets = coco_results(root / "synth")
    (root / "dets.json").write_text(json.dumps(dets))
    return {"root": root, "images": root / "synth", "backbone": backbone, "checkpoint": checkpoint, "dets": dets,
            "dets_file": root / "dets.json"}


def _lines(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _clipped(det, w, h):
    x, y, bw, bh = det["bbox"]
    return [min(max(x, 0), w), min(max(y, 0), h), min(max(x + bw, 0), w), min(max(y + bh, 0), h)]


def _by_image(dets, images: Path):
    out = {}
    for i, d in enumerate(dets):
        out.setdefault(d["file_name"], []).append((i, d))
    return {images / name: v for name, v in out.items()}


def test_folder_matches_single_image_calls_and_loads_once(folder, tmp_path, monkeypatch):
    import moca3d_cli.model.backbone as backbone_mod
    import moca3d_cli.predictor as predictor_mod

    calls = {"model": 0, "backbone": 0}
    real_model, real_backbone = predictor_mod.load_network, backbone_mod.load_backbone

    def count_model(*a, **k):
        calls["model"] += 1
        return real_model(*a, **k)

    def count_backbone(*a, **k):
        calls["backbone"] += 1
        return real_backbone(*a, **k)

    monkeypatch.setattr(predictor_mod, "load_network", count_model)
    monkeypatch.setattr(backbone_mod, "load_backbone", count_backbone)
    out = tmp_path / "pred"
    assert main(["predict", str(folder["images"]), "--detections", str(folder["dets_file"]), "--checkpoint",
                 str(folder["checkpoint"]), "--backbone", str(folder["backbone"]), "--out", str(out),
                 "--device", "cpu", "--batch-size", "8", "--overlays", "--quiet"]) == 0
    assert calls == {"model": 1, "backbone": 1}
    lines = _lines(out / "predictions.jsonl")
    assert len(lines) == len(folder["dets"])
    manifest = read_manifest(out, "predict")
    assert manifest["stats"]["images"] == len({d["file_name"] for d in folder["dets"]})
    assert manifest["stats"]["bad_images"] == 0
    assert {x["role"] for x in manifest["inputs"]} == {"checkpoint", "backbone", "detections"}

    # The same boxes, one image per call (fresh single-image passes) and all images as one API batch.
    predictor = Predictor.from_files(folder["checkpoint"], folder["backbone"], device="cpu")
    per_image = _by_image(folder["dets"], folder["images"])
    paths = sorted(per_image)
    boxes = []
    for p in paths:
        h, w = cv2.imread(str(p)).shape[:2]
        boxes.append(np.array([_clipped(d, w, h) for _, d in per_image[p]]))
    singles = [predictor(p, b) for p, b in zip(paths, boxes, strict=True)]
    batched = predictor.batch(paths, boxes)
    by_det = {(line["image"], line["detection"]): line for line in lines}
    for p, single, batch in zip(paths, singles, batched, strict=True):
        for (det_index, det), s, b in zip(per_image[p], single, batch, strict=True):
            for key in ("corners_px", "depths_m", "depths_virtual", "corners_cam_m"):
                np.testing.assert_allclose(getattr(b, key), getattr(s, key), rtol=1e-5, atol=1e-5, err_msg=key)
            np.testing.assert_allclose(b.cuboid.center_cam_m, s.cuboid.center_cam_m, rtol=1e-5, atol=1e-5)
            line = by_det[(str(p), det_index)]
            assert line["score"] == det["score"] and line["category_id"] == det["category_id"]
            assert line["valid"] is True and line["K_assumed"] is True
            # The folder run's JSONL (written to 1e-5 px, 1e-6 m) holds the single calls' numbers to 1e-5.
            np.testing.assert_allclose(line["corners_px"], s.corners_px, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(line["depths_m"], s.depths_m, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(line["corners_cam_m"], s.corners_cam_m, rtol=1e-5, atol=1e-6)
            # (Not the dimensions: a random model's near-flat cuboids make the rectified sizes ill-conditioned.)
            np.testing.assert_allclose(line["cuboid"]["center_cam_m"], s.cuboid.center_cam_m, rtol=1e-5, atol=1e-6)
    # Overlays: one PNG per image with boxes, same size as the picture.
    first = paths[0]
    over = cv2.imread(str(out / "overlays" / (first.relative_to(folder["images"]).as_posix() + ".png")))
    assert over.shape == cv2.imread(str(first)).shape

    # A single-image CLI call writes the same object as the folder run's line.
    p = paths[0]
    single_out = tmp_path / "single"
    args = ["predict", str(p), "--checkpoint", str(folder["checkpoint"]), "--backbone", str(folder["backbone"]),
            "--out", str(single_out), "--device", "cpu", "--quiet"]
    for b in boxes[0]:
        args += ["--box", ",".join(repr(float(v)) for v in b)]
    assert main(args) == 0
    objects = json.loads((single_out / "predictions.json").read_text())["objects"]
    for obj, (det_index, _) in zip(objects, per_image[p], strict=True):
        line = by_det[(str(p), det_index)]
        np.testing.assert_allclose(obj["corners_px"], line["corners_px"], atol=1.001e-3)
        np.testing.assert_allclose(obj["cuboid"]["center_cam_m"], line["cuboid"]["center_cam_m"], atol=1.001e-4)


def test_coco_images_table_min_score_and_categories(folder, tmp_path):
    dets = folder["dets"]
    names = sorted({d["file_name"] for d in dets})
    table = {"images": [{"id": 100 + i, "file_name": n} for i, n in enumerate(names)],
             "annotations": [{"image_id": 100 + names.index(d["file_name"]),
                              **{k: v for k, v in d.items() if k != "file_name"}} for d in dets]}
    path = tmp_path / "coco.json"
    path.write_text(json.dumps(table))
    cat = dets[0]["category_id"]
    out = tmp_path / "pred"
    assert main(["predict", str(folder["images"]), "--detections", str(path), "--min-score", "0.8",
                 "--categories", f"{cat},999", "--checkpoint", str(folder["checkpoint"]), "--backbone",
                 str(folder["backbone"]), "--out", str(out), "--device", "cpu", "--quiet"]) == 0
    lines = _lines(out / "predictions.jsonl")
    expected = [i for i, d in enumerate(dets) if d["score"] >= 0.8 and d["category_id"] == cat]
    assert expected and sorted(line["detection"] for line in lines) == expected
    assert {line["category_id"] for line in lines} == {cat}
    assert all(r["state"] in ("complete", "fresh") for r in chain(out)), chain(out)


def _small_folder(folder, directory: Path, n: int = 3):
    """The first n pictures of the folder, copied flat into `directory`, and their detections by file name."""
    directory.mkdir()
    good = sorted(_by_image(folder["dets"], folder["images"]))[:n]
    dets = []
    for p in good:
        (directory / p.name).write_bytes(p.read_bytes())
        dets += [{**d, "file_name": p.name} for d in folder["dets"] if folder["images"] / d["file_name"] == p]
    return good, dets


def test_bad_picture_is_skipped_by_name(folder, tmp_path, capsys):
    images = tmp_path / "imgs"
    good, dets = _small_folder(folder, images)
    (images / "broken.jpg").write_bytes(b"\xff\xd8 not really a jpeg")
    dets.append({"file_name": "broken.jpg", "bbox": [1, 1, 10, 10], "score": 0.9, "category_id": 1})
    (tmp_path / "d.json").write_text(json.dumps(dets))
    out = tmp_path / "pred"
    capsys.readouterr()
    assert main(["predict", str(images), "--detections", str(tmp_path / "d.json"), "--checkpoint",
                 str(folder["checkpoint"]), "--backbone", str(folder["backbone"]), "--out", str(out),
                 "--device", "cpu"]) == 0
    text = capsys.readouterr().out
    assert "broken.jpg" in text and "1 picture(s) could not be read" in text
    lines = _lines(out / "predictions.jsonl")
    assert {Path(line["image"]).name for line in lines} == {p.name for p in good}
    assert read_manifest(out, "predict")["stats"]["bad_images"] == 1


def test_resume_after_sigkill(folder, tmp_path):
    """A run killed mid-way (SIGKILL) continues with --resume: every box exactly once, same as a clean run."""
    out = tmp_path / "pred"
    args = ["predict", str(folder["images"]), "--detections", str(folder["dets_file"]), "--checkpoint",
            str(folder["checkpoint"]), "--backbone", str(folder["backbone"]), "--out", str(out), "--device", "cpu",
            "--batch-size", "1", "--quiet"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "moca3d_cli.cli", *args], env=env, cwd=ROOT)
    jsonl = out / "predictions.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if jsonl.is_file() and jsonl.read_bytes().count(b"\n") >= 5:
            break
        time.sleep(0.005)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "manifest.json").exists()
    partial = jsonl.read_bytes()
    assert 5 <= partial.count(b"\n") < len(folder["dets"])
    with open(jsonl, "ab") as f:        # and a torn last line, as a kill inside write() leaves
        f.write(b'{"image": "half a li')
    assert main(["predict"] + args[1:] + ["--resume"]) == 0
    lines = _lines(jsonl)
    assert sorted((line["image"], line["detection"]) for line in lines) == sorted(
        (str(folder["images"] / d["file_name"]), i) for i, d in enumerate(folder["dets"]))
    assert read_manifest(out, "predict")["stats"]["skipped_done"] >= 1
    # Without --resume the finished folder is not touched.
    assert main(["predict"] + args[1:]) == 1


def _video(path: Path, frames: list[np.ndarray], fps: float = 5.0) -> Path:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()
    return path


def test_video_frames_and_overlay_mp4(folder, tmp_path):
    per_image = _by_image(folder["dets"], folder["images"])
    p = sorted(per_image)[0]
    bgr = cv2.imread(str(p))
    h, w = bgr.shape[:2]
    frames = [np.roll(bgr, 4 * k, axis=1) for k in range(6)]
    video = _video(tmp_path / "clip.mp4", frames)
    box = _clipped(per_image[p][0][1], w, h)
    dets = [{"image_id": k, "bbox": [box[0], box[1], box[2] - box[0], box[3] - box[1]], "score": 0.9,
             "category_id": 3} for k in (0, 2, 3, 5)]
    (tmp_path / "v.json").write_text(json.dumps(dets))
    out = tmp_path / "pred"
    assert main(["predict", str(video), "--detections", str(tmp_path / "v.json"), "--checkpoint",
                 str(folder["checkpoint"]), "--backbone", str(folder["backbone"]), "--out", str(out),
                 "--device", "cpu", "--overlays", "--batch-size", "2", "--quiet"]) == 0
    lines = _lines(out / "predictions.jsonl")
    assert [line["frame"] for line in lines] == [0, 2, 3, 5]
    assert all(line["image"] == str(video) and line["valid"] for line in lines)
    cap = cv2.VideoCapture(str(out / "overlay.mp4"))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, first = cap.read()
    cap.release()
    # Frame 0 carries the drawing; the reference is the same frame decoded from the input video.
    ok_in, decoded = cv2.VideoCapture(str(video)).read()
    assert n == 6 and ok and ok_in and first.shape == decoded.shape
    assert np.abs(first.astype(int) - decoded.astype(int)).mean() > 0.5
    # The frame's prediction is the picture's prediction (same pixels, same box), up to the codec.
    predictor = Predictor.from_files(folder["checkpoint"], folder["backbone"], device="cpu")
    [r] = predictor(decoded, [box], color="bgr")
    np.testing.assert_allclose(lines[0]["corners_px"], r.corners_px, atol=1e-3)


def test_nan_checkpoint_and_absurd_K(folder, tmp_path, capsys):
    nan_ckpt = tiny_checkpoint(tmp_path / "nan.safetensors", nan=True)
    good, dets = _small_folder(folder, tmp_path / "imgs")
    (tmp_path / "dets.json").write_text(json.dumps(dets))
    p = good[0]
    h, w = cv2.imread(str(p)).shape[:2]
    box = f"{w * 0.2:.1f},{h * 0.2:.1f},{w * 0.6:.1f},{h * 0.6:.1f}"
    base = ["--backbone", str(folder["backbone"]), "--device", "cpu"]
    cases = {
        "nan single": (["predict", str(p), "--box", box, "--checkpoint", str(nan_ckpt)], "non-finite"),
        "nan folder": (["predict", str(tmp_path / "imgs"), "--detections", str(tmp_path / "dets.json"),
                        "--checkpoint", str(nan_ckpt)], "non-finite corners or depths for every box"),
        "K 1e300": (["predict", str(p), "--box", box, "--checkpoint", str(folder["checkpoint"]),
                     "--K", f"1e300,1e300,{w / 2},{h / 2}"], "fx = 1e+300 px is not a camera's focal length"),
        "K folder": (["predict", str(tmp_path / "imgs"), "--detections", str(tmp_path / "dets.json"), "--checkpoint",
                      str(folder["checkpoint"]), "--K", "1e300,1e300,300,200"], "not one picture could be predicted"),
        "K far centre": (["predict", str(p), "--box", box, "--checkpoint", str(folder["checkpoint"]),
                          "--K", f"{h},{h},1e9,{h / 2}"], "cx = 1e+09 px is far outside"),
    }
    for name, (args, needle) in cases.items():
        out = tmp_path / name.replace(" ", "_")
        capsys.readouterr()
        assert main(args + base + ["--out", str(out)]) == 1, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and needle in err[0], (name, err)
        assert not (out / "manifest.json").exists()
    # The folder run flagged every box invalid in strict JSON (no NaN / Infinity tokens) before it refused.
    text = (tmp_path / "nan_folder" / "predictions.jsonl").read_text()
    lines = [json.loads(line, parse_constant=lambda c: pytest.fail(f"non-strict JSON token {c}"))
             for line in text.splitlines()]
    assert lines and all(line["valid"] is False and line["corners_px"] is None for line in lines)


def test_bad_detections_files_are_one_line(folder, tmp_path, capsys):
    cases = {
        "not json": ("{oops", "not valid JSON"),
        "bbox of 3": (json.dumps([{"file_name": "a.jpg", "bbox": [1, 2, 3], "score": 1}]), "detection 0 field 'bbox'"),
        "negative width": (json.dumps([{"file_name": "a.jpg", "bbox": [1, 2, -3, 4]}]), "must be positive"),
        "no image": (json.dumps([{"bbox": [1, 2, 3, 4]}]), "needs 'image_id'"),
        "score text": (json.dumps([{"image_id": 1, "bbox": [1, 2, 3, 4], "score": "high"}]), "field 'score'"),
        "a number": ("5", "expected COCO results"),
        "images not a list": (json.dumps({"images": True, "annotations": []}), "field 'images'"),
    }
    for name, (text, needle) in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.json"
        path.write_text(text)
        out = tmp_path / "out"
        capsys.readouterr()
        assert main(["predict", str(folder["images"]), "--detections", str(path), "--checkpoint",
                     str(folder["checkpoint"]), "--backbone", str(folder["backbone"]), "--out", str(out),
                     "--device", "cpu"]) == 1, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], (name, err)
        assert not out.exists(), name


def test_box_files_per_picture_and_fixed_boxes(folder, tmp_path, capsys):
    per_image = _by_image(folder["dets"], folder["images"])
    a, b, c = sorted(per_image)[:3]
    images, box_dir = tmp_path / "imgs", tmp_path / "boxes"
    (images / "sub").mkdir(parents=True)
    box_dir.mkdir()
    (box_dir / "sub").mkdir()
    for p, rel in ((a, "a.jpg"), (b, "sub/b.jpg"), (c, "c.jpg")):
        (images / rel).write_bytes(p.read_bytes())
    h, w = cv2.imread(str(a)).shape[:2]
    (box_dir / "a.json").write_text(json.dumps([{"box": _clipped(d, w, h), "id": i} for i, d in per_image[a]]))
    (box_dir / "sub" / "b.json").write_text("[[1, 2, 3]]")          # a broken box file: that picture is skipped
    out = tmp_path / "pred"
    common = ["--checkpoint", str(folder["checkpoint"]), "--backbone", str(folder["backbone"]), "--device", "cpu"]
    capsys.readouterr()
    assert main(["predict", str(images), "--boxes", str(box_dir), "--out", str(out)] + common) == 0
    assert "b.json" in capsys.readouterr().out
    lines = _lines(out / "predictions.jsonl")
    assert {line["image"] for line in lines} == {str(images / "a.jpg")} and len(lines) == len(per_image[a])
    stats = read_manifest(out, "predict")["stats"]
    assert (stats["bad_images"], stats["without_boxes"]) == (1, 1)
    # --box with several pictures: the same box on each.
    out2 = tmp_path / "fixed"
    assert main(["predict", str(images / "a.jpg"), str(images / "c.jpg"), "--box", "10,10,60,50", "--out", str(out2),
                 "--quiet"] + common) == 0
    lines = _lines(out2 / "predictions.jsonl")
    assert [(Path(line["image"]).name, line["box_px"]) for line in lines] == [("a.jpg", [10, 10, 60, 50]),
                                                                               ("c.jpg", [10, 10, 60, 50])]


def test_one_schema_for_box_detections_and_folder_runs(folder, tmp_path):
    """`--box` and `--detections` on one picture write the same files; a folder run's lines hold the same
    objects, and every record names its detection as the detector gave it (image_id, file_name)."""
    name = folder["dets"][0]["file_name"]
    image = folder["images"] / name
    mine = [(i, d) for i, d in enumerate(folder["dets"]) if d["file_name"] == name]
    table = {"images": [{"id": 7, "file_name": name}],
             "annotations": [{"image_id": 7, "bbox": d["bbox"], "score": d["score"], "category_id": d["category_id"]}
                             for _, d in mine]}
    (tmp_path / "coco.json").write_text(json.dumps(table))
    common = ["--checkpoint", str(folder["checkpoint"]), "--backbone", str(folder["backbone"]), "--device", "cpu",
              "--quiet"]
    assert main(["predict", str(image), "--detections", str(tmp_path / "coco.json"), "--out", str(tmp_path / "det"),
                 *common]) == 0
    h, w = cv2.imread(str(image)).shape[:2]
    boxes = [_clipped(d, w, h) for _, d in mine]
    args = [a for b in boxes for a in ("--box", ",".join(f"{v:.6f}" for v in b))]
    assert main(["predict", str(image), *args, "--out", str(tmp_path / "box"), *common]) == 0
    assert main(["predict", str(image), str(image), "--detections", str(tmp_path / "coco.json"), "--out",
                 str(tmp_path / "many"), *common]) == 0
    assert main(["predict", str(image), *args, "--out", str(tmp_path / "free"), *common,
                 "predict.free_corners=true"]) == 0
    for run in ("det", "box", "free"):
        assert sorted(p.name for p in (tmp_path / run).iterdir()) == ["manifest.json", "overlay.png",
                                                                       "predictions.json"]
    plain, free = (cv2.imread(str(tmp_path / run / "overlay.png")).astype(int) for run in ("box", "free"))
    assert (np.abs(plain - free).sum(axis=2) > 30).sum() > 50          # the free corners' labels drawn
    det = json.loads((tmp_path / "det" / "predictions.json").read_text())["objects"]
    box = json.loads((tmp_path / "box" / "predictions.json").read_text())["objects"]
    lines = _lines(tmp_path / "many" / "predictions.jsonl")[:len(mine)]
    assert [o["detection"] for o in det] == list(range(len(mine))) == [line["detection"] for line in lines]
    assert all(o["image_id"] == 7 and o["file_name"] == name and o["score"] == d["score"]
               for o, (_, d) in zip(det, mine, strict=True))
    assert all(o["image_id"] is None and o["file_name"] == image.name and o["score"] is None for o in box)
    assert all(line["image_id"] == 7 and line["file_name"] == name for line in lines)
    shared = set(det[0]) - {"index", "id"}
    for o_det, o_box, line in zip(det, box, lines, strict=True):
        assert shared <= set(o_box) and shared <= set(line)
        np.testing.assert_allclose(o_det["corners_px"], o_box["corners_px"], atol=2e-3)
        np.testing.assert_allclose(o_det["cuboid"]["center_cam_m"], line["cuboid"]["center_cam_m"], atol=2e-4)


def test_detections_that_match_no_input_are_an_error_naming_the_first(folder, tmp_path, capsys):
    """The synth JSON's own image_ids against a folder exited 0 with an empty predictions.jsonl."""
    synth = json.loads(sorted((folder["images"] / "Omni3D").glob("Syn*.json"))[0].read_text())
    by_id = [{"image_id": a["image_id"], "bbox": [10, 10, 40, 30], "score": 0.9, "category_id": 1}
             for a in synth["annotations"]]
    (tmp_path / "ids.json").write_text(json.dumps(by_id))
    common = ["--checkpoint", str(folder["checkpoint"]), "--backbone", str(folder["backbone"]), "--device", "cpu"]
    capsys.readouterr()
    assert main(["predict", str(folder["images"]), "--detections", str(tmp_path / "ids.json"),
                 "--out", str(tmp_path / "none")] + common) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert f"the first: image_id {by_id[0]['image_id']!r}" in err[0] and "'images' list" in err[0], err[0]
    assert "the inputs are 'SynKITTI/images/" in err[0] or "the inputs are 'Syn" in err[0], err[0]
    assert not (tmp_path / "none").exists()
    # One picture named alone, its detections elsewhere: the same line.
    picture = sorted(_by_image(folder["dets"], folder["images"]))[0]
    assert main(["predict", str(picture), "--detections", str(tmp_path / "ids.json"),
                 "--out", str(tmp_path / "one")] + common) == 1
    assert "names an input" in capsys.readouterr().err
    # Part of them matched: the run goes on and says how many.
    good, dets = _small_folder(folder, tmp_path / "imgs", n=2)
    (tmp_path / "part.json").write_text(json.dumps(dets + by_id[:3]))
    assert main(["predict", str(tmp_path / "imgs"), "--detections", str(tmp_path / "part.json"),
                 "--out", str(tmp_path / "part")] + common) == 0
    out = capsys.readouterr().out
    assert f"{len(dets)} of {len(dets) + 3} detection(s) matched the inputs; 3 name pictures not among them " \
           f"(the first: image_id {by_id[0]['image_id']!r})" in out, out
