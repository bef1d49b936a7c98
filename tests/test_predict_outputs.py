"""`moca3d predict` outputs that must fit and stay honest (issue 32): a 255-byte picture name gets an overlay name
that fits the file system, `--resume` never takes a picture whose overlay is missing as done, and a picture with
more detections than `predict.max_boxes_per_image` gets the highest-scoring ones and a line saying so."""

import json
import os
from pathlib import Path

from test_predict_many import _lines, _small_folder, folder  # noqa: F401  (the module fixture)

from moca3d_cli.artifacts import read_manifest
from moca3d_cli.cli import main
from moca3d_cli.stages.predict.folder import NAME_MAX_BYTES, fit_name


def _common(folder):  # noqa: F811
    return ["--checkpoint", str(folder["checkpoint"]), "--backbone", str(folder["backbone"]), "--device", "cpu"]


def test_fit_name_keeps_short_names_and_hashes_long_ones():
    assert fit_name("d/x.jpg", ".png") == "d/x.jpg.png"
    long_a, long_b = "é" * 120 + "a.jpg", "é" * 120 + "b.jpg"     # 245 bytes each: + .png is over 255
    a, b = fit_name("d/" + long_a, ".png"), fit_name("d/" + long_b, ".png")
    assert a != b and a.startswith("d/é") and a.endswith(".png")
    assert all(len(os.fsencode(n.split("/")[-1])) <= NAME_MAX_BYTES for n in (a, b))
    assert fit_name("d/" + long_a, ".png") == a                   # the same name every run (--resume)


def test_a_255_byte_name_gets_an_overlay_that_fits_and_resume_redoes_a_missing_overlay(folder, tmp_path,  # noqa: F811
                                                                                       capsys):
    images = tmp_path / "imgs"
    good, dets = _small_folder(folder, images, n=3)
    long_name = "x" * (NAME_MAX_BYTES - 4) + ".jpg"                  # 255 bytes: the longest name there is
    (images / good[1].name).rename(images / long_name)
    dets = [{**d, "file_name": long_name if d["file_name"] == good[1].name else d["file_name"]} for d in dets]
    (tmp_path / "d.json").write_text(json.dumps(dets))
    out = tmp_path / "pred"
    args = ["--quiet", "predict", str(images), "--detections", str(tmp_path / "d.json"), "--out", str(out),
            "predict.overlays=true", *_common(folder)]
    assert main(args) == 0, capsys.readouterr().err
    overlays = sorted(p.name for p in (out / "overlays").iterdir())
    assert len(overlays) == 3 and all(len(os.fsencode(n)) <= NAME_MAX_BYTES for n in overlays)
    # An overlay lost (a run that died between its line and its picture): --resume predicts that picture again.
    lost = next(p for p in (out / "overlays").iterdir() if p.name.startswith("xxx"))
    lost.unlink()
    (out / "manifest.json").unlink()
    before = _lines(out / "predictions.jsonl")
    assert main([*args, "--resume"]) == 0, capsys.readouterr().err
    assert lost.is_file()
    after = _lines(out / "predictions.jsonl")
    assert sorted(map(json.dumps, after)) == sorted(map(json.dumps, before))     # each box once, as before
    assert read_manifest(out, "predict")["stats"]["skipped_done"] == 2


def test_detections_over_the_cap_keep_the_highest_scoring_with_a_line(folder, tmp_path, capsys):  # noqa: F811
    images = tmp_path / "imgs"
    good, dets = _small_folder(folder, images, n=1)
    name = good[0].name
    many = [{"file_name": name, "bbox": [5 + i % 50, 5 + i % 30, 20, 20], "score": (i % 997) / 1000,
             "category_id": 1} for i in range(5000)]
    (tmp_path / "d.json").write_text(json.dumps(many))
    out = tmp_path / "pred"
    capsys.readouterr()
    assert main(["predict", str(images), "--detections", str(tmp_path / "d.json"), "--out", str(out),
                 "predict.max_boxes_per_image=7", *_common(folder)]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "5000 detections, over predict.max_boxes_per_image=7" in text
    lines = _lines(out / "predictions.jsonl")
    assert len(lines) == 7 and min(line["score"] for line in lines) >= 0.99
    assert read_manifest(out, "predict")["stats"]["over_cap_dropped"] == 4993
    # typed boxes over the cap: one line, nothing predicted
    boxes = tmp_path / "boxes.json"
    boxes.write_text(json.dumps([[1, 1, 9, 9]] * 8))
    assert main(["--quiet", "predict", str(images / name), "--boxes", str(boxes), "--out", str(tmp_path / "one"),
                 "predict.max_boxes_per_image=7", *_common(folder)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "8 boxes, over predict.max_boxes_per_image=7" in err[0]
    assert not Path(tmp_path / "one").exists()
