"""Config, artifacts, letterbox and ordering: the shared foundation."""

import json
from dataclasses import dataclass, field

import numpy as np
import pytest

from moca3d_cli.artifacts import chain, publish, read_manifest
from moca3d_cli.cli import main
from moca3d_cli.config import load_sections, parse_overrides
from moca3d_cli.errors import MocaError
from moca3d_cli.geometry import canonical_order, letterbox, padding_masks


@dataclass
class Inner:
    lr: float = 1e-3
    layers: int = 2


@dataclass
class Outer:
    name: str = "x"
    inner: Inner = field(default_factory=Inner)


def test_overrides_typed_and_nested():
    cfg = load_sections(None, ["o.inner.lr=3e-4", "o.inner.layers=4", "o.name=run"], {"o": Outer})["o"]
    assert cfg.inner.lr == 3e-4 and cfg.inner.layers == 4 and cfg.name == "run"
    assert parse_overrides(["a.b=1"]) == {"a": {"b": 1}}


def test_unknown_key_lists_valid_keys():
    with pytest.raises(MocaError, match=r"unknown key 'o.inner.lrr'.*o.inner.lr, o.inner.layers"):
        load_sections(None, ["o.inner.lrr=1"], {"o": Outer})
    with pytest.raises(MocaError, match="reads the sections o"):
        load_sections(None, ["train.lr=1"], {"o": Outer})


def test_wrong_type_rejected():
    with pytest.raises(MocaError, match="'o.inner.layers' must be an integer"):
        load_sections(None, ["o.inner.layers=abc"], {"o": Outer})


def test_publish_is_atomic_and_id_is_deterministic(tmp_path):
    out = tmp_path / "a"
    with pytest.raises(RuntimeError):
        with publish(out, "prepared", {"x": 1}, []) as pub:
            (pub.path / "f.txt").write_text("hi")
            raise RuntimeError("boom")
    assert not out.exists() and list(tmp_path.iterdir()) == []
    ids = []
    for name in ("a", "b"):
        with publish(tmp_path / name, "prepared", {"x": 1}, []) as pub:
            (pub.path / "f.txt").write_text("hi")
        ids.append(read_manifest(tmp_path / name, "prepared")["id"])
    assert ids[0] == ids[1]
    with pytest.raises(MocaError, match="expected 'eval'"):
        read_manifest(tmp_path / "a", "eval")


def test_status_reports_stale_upstream(tmp_path, capsys):
    from moca3d_cli.artifacts import input_ref
    with publish(tmp_path / "up", "prepared", {"x": 1}, []) as pub:
        (pub.path / "f").write_text("1")
    with publish(tmp_path / "down", "features", {}, [input_ref("prepared", tmp_path / "up")]) as pub:
        (pub.path / "g").write_text("2")
    assert [r["state"] for r in chain(tmp_path / "down")] == ["complete", "fresh"]
    assert main(["status", str(tmp_path / "down")]) == 0
    with publish(tmp_path / "up", "prepared", {"x": 2}, [], overwrite=True) as pub:
        (pub.path / "f").write_text("1")
    assert chain(tmp_path / "down")[1]["state"].startswith("stale")
    assert main(["status", str(tmp_path / "down")]) == 1


def test_cli_error_is_one_line(tmp_path, capsys):
    assert main(["status", str(tmp_path / "nope")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope" in err[0]


def test_reference_letterbox_and_ordering_cases(reference):
    cases = json.loads((reference / "metric_cases.json").read_text())
    for c in cases["letterbox_cases"]:
        lb = letterbox(c["W"], c["H"])
        assert (lb.scale, lb.new_w, lb.new_h, lb.pad_left, lb.pad_top) == (c["scale"], c["new_w"], c["new_h"],
                                                                           c["pad_left"], c["pad_top"])
    for c in cases["ordering_cases"]:
        order = canonical_order(np.array(c["input_uv"]))
        assert np.array(c["input_uv"])[order].tolist() == c["output_uv"]
        assert np.array(c["input_depth"])[order].tolist() == c["output_depth"]


def test_longest_side_512_is_still_padded():
    lb = letterbox(512, 384)
    mask = lb.padding_mask()
    assert mask.shape == (512, 512) and lb.pad_top == 64 and mask[:64].all() and not mask[64:448].any()
    assert (padding_masks([lb.pad_left], [lb.pad_top], [lb.new_w], [lb.new_h])[0] == mask).all()


def test_plain_folder_inputs_are_fingerprinted(tmp_path):
    from moca3d_cli.artifacts import input_ref
    hf = tmp_path / "hf"
    hf.mkdir()
    (hf / "config.json").write_text("{}")
    (hf / "model.safetensors").write_bytes(b"weights")
    ref = input_ref("sam2", hf)
    assert ref["id"].startswith("sha256:")
    with publish(tmp_path / "p", "prepared", {}, [ref]) as pub:
        (pub.path / "f").write_text("1")
    assert chain(tmp_path / "p")[1]["state"] == "fresh"
    (hf / "model.safetensors").write_bytes(b"other weights")
    assert chain(tmp_path / "p")[1]["state"].startswith("stale")


def test_recipe_by_name_ignores_a_folder_of_that_name(tmp_path, monkeypatch):
    from moca3d_cli.config import recipe_path
    monkeypatch.chdir(tmp_path)
    (tmp_path / "demo").mkdir()
    assert recipe_path("demo").name == "demo.yaml" and recipe_path("demo").is_file()
    assert recipe_path("pipelines/omni3d_paper.yaml").is_file()
    with pytest.raises(MocaError, match="recipe not found"):
        recipe_path("nonexistent")
