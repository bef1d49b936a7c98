"""The 512 letterbox and the canonical corner order against the reference's cases."""

import json

import numpy as np

from moca3d_cli.geometry import canonical_order, letterbox, padding_masks

REFERENCE_SIDE_PX = 512   # the reference's cases are for its 512 letterbox


def test_reference_letterbox_cases(reference):
    for c in json.loads((reference / "metric_cases.json").read_text())["letterbox_cases"]:
        lb = letterbox(c["W"], c["H"], REFERENCE_SIDE_PX)
        got = {"scale": lb.scale, "new_w": lb.new_w, "new_h": lb.new_h, "pad_left": lb.pad_left, "pad_top": lb.pad_top}
        assert got == {k: c[k] for k in got}, f"letterbox of {c['W']}x{c['H']}"


def test_reference_ordering_cases(reference):
    for i, c in enumerate(json.loads((reference / "metric_cases.json").read_text())["ordering_cases"]):
        order = canonical_order(np.array(c["input_uv"]))
        assert np.array(c["input_uv"])[order].tolist() == c["output_uv"], f"ordering case {i}: corners"
        assert np.array(c["input_depth"])[order].tolist() == c["output_depth"], f"ordering case {i}: depths"


def test_longest_side_512_is_still_padded():
    lb = letterbox(512, 384, REFERENCE_SIDE_PX)
    mask = lb.padding_mask()
    assert mask.shape == (REFERENCE_SIDE_PX, REFERENCE_SIDE_PX)
    assert lb.pad_top == 64
    assert mask[:64].all(), "the top 64 rows are padding"
    assert not mask[64:448].any(), "the image rows are not padding"
    assert (padding_masks([lb.pad_left], [lb.pad_top], [lb.new_w], [lb.new_h], lb.size)[0] == mask).all()
