"""docs/eval_detector.py, which regenerates docs/eval.md's 3D-detector example: its stand-in peer is
read as the Omni3D format with no box dropped (every perturbed GT box still a cuboid), matches every
GT, and scores below the GT it came from."""

import importlib.util
import json
from pathlib import Path

from recipes import eval_config

from moca3d_cli.stages.eval.ap import AP_FILE
from moca3d_cli.stages.eval.evaluate import run_eval

SCRIPT = Path(__file__).resolve().parent.parent / "docs" / "eval_detector.py"


def test_the_stand_ins_score_as_described(small_pipeline, tmp_path):
    spec = importlib.util.spec_from_file_location("eval_detector", SCRIPT)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    dets, peer = tmp_path / "dets.json", tmp_path / "peer" / "predictions_omni3d.json"
    peer.parent.mkdir()
    script.write_inputs(small_pipeline.prepared, dets, peer, seed=0)
    detections = json.loads(dets.read_text())
    assert all(d["bbox"][2] > 0 and d["bbox"][3] > 0 and 0 < d["score"] < 1 for d in detections)
    m = run_eval(eval_config(), small_pipeline.prepared, tmp_path / "eval", predictions=peer, ap=True)
    matching = m["matching"]
    assert sum(matching["n_invalid_detections"].values()) == 0 and matching["n_detections"] == len(detections)
    assert m["total"]["n_missed"] == 0 and 0.05 < m["total"]["iou3d"] < 0.9
    assert json.loads((tmp_path / "eval" / AP_FILE).read_text())["total"]["AP3D"] > 0
