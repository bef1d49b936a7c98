"""Overlay labels in a crowded scene: each box's "#detection score category" clear of the others."""

import numpy as np

from moca3d_cli.draw import label_origin


def test_labels_of_boxes_on_top_of_each_other_do_not_overlap():
    image = np.zeros((400, 600, 3), np.uint8)
    taken: list = []
    boxes = [[100, 120, 220, 260]] * 4 + [[110, 125, 230, 262], [0, 0, 50, 30]]
    origins = [label_origin(image, f"#{83 + k} 0.90 15", b, 0.5, taken) for k, b in enumerate(boxes)]
    for i, (x, y, w, h) in enumerate(taken):
        assert 0 <= x and x + w <= 600 and h <= y <= 400, taken[i]
        for a, b, aw, bh in taken[:i]:
            assert x + w < a or a + aw < x or y < b - bh or b < y - h, (taken[i], (a, b, aw, bh))
    assert len({y for _, y in origins[:4]}) == 4
    # A lone box keeps its label where it always was: just above its top-left corner.
    assert label_origin(image, "#0", [100, 120, 220, 260], 0.5, []) == (102, 116)
