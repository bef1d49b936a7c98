"""Property-based tests of the readers of users' files (issue 23 item 6): the Omni3D annotation reader (and
prepare's processing of what it returns), the predictions readers (JSON lines, Omni3D list), COCO detections,
--boxes files, recipes and manifests. Any input gives a result or one MocaError line — never another
exception, never a hang. The default run tries a bounded number of examples per reader; `-m slow` many more.
"""

import json
import math
import os
import uuid

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from moca3d_cli.artifacts import chain, read_manifest
from moca3d_cli.config.data import PrepareConfig
from moca3d_cli.data.detections import read_detections
from moca3d_cli.data.omni3d import read_omni3d
from moca3d_cli.data.omni3d_predictions import read_omni3d_predictions
from moca3d_cli.data.predictions import read_predictions
from moca3d_cli.errors import MocaError
from moca3d_cli.recipe_loader import load_sections
from moca3d_cli.stages.predict.settings import read_boxes_file
from moca3d_cli.stages.prepare import process_file
from moca3d_cli.stages.train import load_recipe

DEFAULT = settings(max_examples=30, deadline=None, suppress_health_check=list(HealthCheck), database=None)
MANY = settings(max_examples=1500, deadline=None, suppress_health_check=list(HealthCheck), database=None)


def fuzz(body, **strategies):
    """Two tests of one property: a bounded number of examples in the default run, many under `-m slow`."""
    return DEFAULT(given(**strategies)(body)), pytest.mark.slow(MANY(given(**strategies)(body)))

scalars = (st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=True, allow_infinity=True)
           | st.text(max_size=12))
values = st.recursive(scalars, lambda inner: st.lists(inner, max_size=9) | st.dictionaries(st.text(max_size=6), inner,
                                                                                            max_size=4), max_leaves=24)


def records(fields: list[str], good: dict):
    """Objects with the reader's own field names, each a plausible value, a wrong value or absent."""
    def field(name):
        return st.one_of(st.just(good[name]), values) if name in good else values
    return st.fixed_dictionaries({}, optional={f: field(f) for f in fields})


def numbers(n, lo=-5.0, hi=50.0):
    return st.lists(st.floats(lo, hi), min_size=n, max_size=n)


IMAGE = {"id": 1, "width": 640, "height": 480, "file_path": "a.jpg",
         "K": [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]}
ANN = {"id": 7, "image_id": 1, "category_name": "car", "valid3D": True, "behind_camera": False,
       "bbox3D_cam": [[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (9.0, 11.0)],
       "center_cam": [0.0, 0.0, 10.0], "dimensions": [2.0, 2.0, 2.0], "bbox2D_tight": [100.0, 100.0, 300.0, 300.0],
       "lidar_pts": 10, "segmentation_pts": 10, "depth_error": 0.1, "truncation": 0.0, "visibility": 1.0}
omni3d_docs = st.fixed_dictionaries(
    {"images": st.lists(records(list(IMAGE), IMAGE), max_size=3) | values,
     "annotations": st.lists(records(list(ANN), ANN), max_size=4) | values},
    optional={"categories": values, "info": st.fixed_dictionaries(
        {}, optional={"name": st.text(max_size=10), "split": st.sampled_from(["train", "val", "x"])})})


def _write(tmp_path_factory, payload, suffix=".json") -> str:
    folder = tmp_path_factory.getbasetemp() / "fuzz"
    folder.mkdir(exist_ok=True)
    path = folder / f"{uuid.uuid4().hex}{suffix}"
    if isinstance(payload, bytes):
        path.write_bytes(payload)
    else:
        path.write_text(payload if isinstance(payload, str) else json.dumps(payload, allow_nan=True))
    return str(path)


def _one_line(call, *args, **kwargs):
    """The reader's result, or None after a MocaError of one line; any other exception fails the test."""
    try:
        return call(*args, **kwargs)
    except MocaError as exc:
        assert "\n" not in str(exc).strip(), str(exc)
        return None


raw_json = st.one_of(st.binary(max_size=60), st.text(max_size=60),
                     st.integers(1, 3000).map(lambda n: "[" * n), st.integers(1, 3000).map(lambda n: '{"a":' * n))


# -- the Omni3D annotation reader, and prepare's vectorised processing of what it accepts -----------------
_PAPER = load_sections("omni3d_paper_3src", None, {"prepare": PrepareConfig})["prepare"]


def _omni3d(tmp_path_factory, doc, name):
    path = _write(tmp_path_factory, doc, name)
    os.rename(path, os.path.join(os.path.dirname(path), name))
    path = os.path.join(os.path.dirname(path), name)
    f = _one_line(read_omni3d, path)
    if f is not None:
        r = process_file(f, _PAPER)
        assert len(r.reason) == len(f.annotations)
        assert math.isfinite(float(r.uv_px.sum())) and math.isfinite(float(r.depth_m.sum()))
    os.unlink(path)


def _omni3d_reader(tmp_path_factory, doc):
    _omni3d(tmp_path_factory, doc, "KITTI_train.json")


test_omni3d_reader, test_omni3d_reader_many = fuzz(_omni3d_reader, doc=omni3d_docs)


def _omni3d_reader_any_bytes_and_info_name(tmp_path_factory, doc):
    _omni3d(tmp_path_factory, doc, "annotations.json")


test_omni3d_reader_any_bytes, test_omni3d_reader_any_bytes_many = fuzz(_omni3d_reader_any_bytes_and_info_name,
                                                                      doc=raw_json | omni3d_docs)


# -- predictions: JSON lines and the Omni3D evaluator's list -------------------------------------------------
line = records(["ann_id", "corners_px", "depths_m", "bbox3d_cam"],
               {"ann_id": 3, "corners_px": [[1.0, 2.0]] * 8, "depths_m": [1.0] * 8, "bbox3d_cam": ANN["bbox3D_cam"]})
jsonl = st.lists(line.map(lambda r: json.dumps(r, allow_nan=True)) | st.text(max_size=20), max_size=5).map("\n".join)


def _jsonl_predictions(tmp_path_factory, text):
    _one_line(read_predictions, _write(tmp_path_factory, text, ".jsonl"))


test_jsonl_predictions, test_jsonl_predictions_many = fuzz(_jsonl_predictions, text=jsonl | raw_json)


INSTANCE = {"image_id": 1, "category_id": 0, "bbox": [1.0, 2.0, 30.0, 40.0], "score": 0.9, "depth": 10.0,
            "bbox3D": ANN["bbox3D_cam"], "center_cam": [0.0, 0.0, 10.0], "dimensions": [2.0, 2.0, 2.0],
            "pose": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]}
ENTRY = {"image_id": 1, "K": IMAGE["K"], "width": 640, "height": 480}
entries = st.lists(st.fixed_dictionaries(
    {}, optional={**{k: st.one_of(st.just(v), values) for k, v in ENTRY.items()},
                  "instances": st.lists(records(list(INSTANCE), INSTANCE), max_size=3) | values}), max_size=3)


def _omni3d_predictions(tmp_path_factory, doc):
    _one_line(read_omni3d_predictions, _write(tmp_path_factory, doc))


test_omni3d_predictions, test_omni3d_predictions_many = fuzz(_omni3d_predictions, doc=entries | values | raw_json)


# -- COCO detections and --boxes --------------------------------------------------------------------------
DETECTION = {"image_id": 1, "file_name": "a.jpg", "bbox": [1.0, 2.0, 3.0, 4.0], "score": 0.5, "category_id": 3}
detections = st.lists(records(list(DETECTION), DETECTION), max_size=4)
detection_docs = detections | st.fixed_dictionaries(
    {}, optional={"images": st.lists(records(["id", "file_name", "file_path"], {"id": 1, "file_name": "a.jpg"}),
                                     max_size=3) | values, "annotations": detections | values,
                  "detections": detections | values})


def _coco_detections(tmp_path_factory, doc):
    _one_line(read_detections, _write(tmp_path_factory, doc))


test_coco_detections, test_coco_detections_many = fuzz(_coco_detections, doc=detection_docs | values | raw_json)


def _boxes_file(tmp_path_factory, doc):
    _one_line(read_boxes_file, _write(tmp_path_factory, doc))


box_items = numbers(4) | records(["box", "id"], {"box": [1.0, 2.0, 3.0, 4.0], "id": "a"}) | values
test_boxes_file, test_boxes_file_many = fuzz(_boxes_file, doc=st.lists(box_items, max_size=4) | values | raw_json)


# -- recipes ----------------------------------------------------------------------------------------------
recipe_docs = st.fixed_dictionaries({}, optional={
    "base": st.sampled_from(["omni3d_paper", "demo", "nope"]) | values,
    "train": st.dictionaries(st.sampled_from(["lr", "epochs", "batch_size", "seed", "warmup_epochs", "nope"]),
                             values, max_size=3) | values,
    "model": st.dictionaries(st.sampled_from(["d_model", "nhead", "heatmap_size", "dropout"]), values,
                             max_size=2) | values,
    "aug": values})


def _recipe(tmp_path_factory, text):
    _one_line(load_recipe, _write(tmp_path_factory, text, ".yaml"))


def _recipes(tmp_path_factory, doc):
    _recipe(tmp_path_factory, json.dumps(doc, allow_nan=True))     # JSON is YAML


test_recipes, test_recipes_many = fuzz(_recipes, doc=recipe_docs)


def _recipes_any_text(tmp_path_factory, text):
    _recipe(tmp_path_factory, text)


yaml_texts = st.text(max_size=80) | st.integers(1, 3000).map(lambda n: "[" * n) | st.integers(1, 300).map(
    lambda n: "".join(" " * i + "- \n" for i in range(n)))
test_recipes_any_text, test_recipes_any_text_many = fuzz(_recipes_any_text, text=yaml_texts)


def _recipe_overrides(pairs):
    _one_line(load_recipe, "omni3d_paper", [f"{k}={v}" for k, v in pairs])


override_pairs = st.lists(st.tuples(st.sampled_from(["train.lr", "train.epochs", "model.nhead", "x", "train"]),
                                    st.text(max_size=12) | st.integers(1, 2000).map(lambda n: "[" * n)), max_size=3)
test_recipe_overrides, test_recipe_overrides_many = fuzz(_recipe_overrides, pairs=override_pairs)


# -- manifests (every stage's input check, and status) ----------------------------------------------------
manifest_docs = st.fixed_dictionaries(
    {"kind": st.sampled_from(["prepared", "features", "train"]) | values, "id": st.just("ab" * 32) | values},
    optional={"schema": st.just(1) | values, "params": values,
              "inputs": st.lists(records(["role", "path", "id", "kind"],
                                         {"role": "prepared", "path": "/nonexistent/x", "id": "sha256:00",
                                          "kind": "prepared"}), max_size=2) | values,
              "outputs": st.lists(records(["path", "bytes", "sha256", "shapes"],
                                          {"path": "f.txt", "bytes": 2, "shapes": {"x": [1]}}), max_size=2) | values})


def _manifests(tmp_path_factory, doc):
    folder = tmp_path_factory.getbasetemp() / "fuzz" / uuid.uuid4().hex
    folder.mkdir(parents=True)
    (folder / "f.txt").write_text("hi")
    (folder / "manifest.json").write_bytes(_payload(doc))
    if _one_line(read_manifest, folder) is not None:
        _one_line(chain, folder)


test_manifests, test_manifests_many = fuzz(_manifests, doc=manifest_docs | values | raw_json)


def _payload(doc) -> bytes:
    if isinstance(doc, bytes):
        return doc
    return (doc if isinstance(doc, str) else json.dumps(doc, allow_nan=True)).encode("utf-8", "surrogatepass")
