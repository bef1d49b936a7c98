"""`moca3d viz` and the drawing helpers it shares with predict and the demo."""

import cv2
import numpy as np

from moca3d_cli import draw
from moca3d_cli.cli import main
from moca3d_cli.data.samples import read_samples
from moca3d_cli.geometry import letterbox
from moca3d_cli.stages.viz import PANEL_PX


def test_viz_draws_the_sample_where_the_targets_say(small_pipeline, tmp_path, capsys):
    p = small_pipeline
    s = read_samples(p.prepared)
    r = int(np.argmax(s.box_px[:, 2] - s.box_px[:, 0]))
    out = tmp_path / "sub" / "viz.png"
    assert main(["viz", str(p.prepared), "--ann-id", str(int(s.ann_id[r])), "--out", str(out)]) == 0
    picture = cv2.imread(str(out))[..., ::-1]
    i = s.image_index[r]
    W, H = int(s.width[i]), int(s.height[i])
    d = PANEL_PX / max(W, H)
    left_w, left_h = round(W * d), round(H * d)
    body_h = max(left_h, 512)
    assert picture.shape[1] == left_w + 8 + 512 and picture.shape[0] > body_h
    top = picture.shape[0] - body_h
    red = np.array(draw.color(0))
    lb = letterbox(W, H, s.letterbox_px)
    # Every corner's dot sits on the stored target: left panel via the letterbox inverse, right panel as stored.
    for k in range(8):
        u, v = lb.from_norm(s.corners_norm[r, k]) * d
        assert np.abs(picture[top + int(round(v)), int(round(u))].astype(int) - red).max() <= 40, k
        u5, v5 = s.corners_norm[r, k] * 512
        assert np.abs(picture[top + int(round(v5)), left_w + 8 + int(round(u5))].astype(int) - red).max() <= 40, k
    # The letterbox padding is tinted, not left black.
    if lb.pad_top > 2:
        assert (picture[top + 1, left_w + 8 + 256] > 40).any()


def test_viz_unknown_ann_id_one_line(small_pipeline, tmp_path, capsys):
    out = tmp_path / "v.png"
    assert main(["viz", str(small_pipeline.prepared), "--ann-id", "99999999", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no sample with ann_id 99999999" in err[0]
    assert not out.exists()


def _cube(z0=5.0, x0=2.0, y0=1.5):
    """A unit cube 5 m ahead, down and to the right, in Omni3D vertex order, projected with f = 100 at (100, 100)."""
    signs = np.array([[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                      [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]])
    pts = 0.5 * signs + np.array([x0, y0, z0])
    uv = 100 * pts[:, :2] / pts[:, 2:] + 100
    return uv, pts[:, 2]


def test_near_face_and_edges():
    uv, z = _cube()
    order = np.array([3, 1, 0, 2, 7, 6, 4, 5])          # corners listed in some other order
    corners, depths = np.empty_like(uv), np.empty_like(z)
    corners[order], depths[order] = uv, z                # vertex v is corner order[v]
    assert draw.nearest_face(order, depths) == 0         # FACES[0] = v0..v3, the z = 4.5 face
    edges = draw.cuboid_edges(order)
    assert {frozenset(e) for e in edges.tolist()} == {frozenset((order[a], order[b])) for a, b in draw.EDGES}
    image = np.zeros((200, 200, 3), np.uint8)
    draw.draw_cuboid(image, corners, order, depths, (255, 0, 0), 1)
    near_mid = (uv[0] + uv[1]) / 2
    far_mid = (uv[4] + uv[5]) / 2
    assert image[int(round(near_mid[1])), int(round(near_mid[0])), 0] > 200        # near edge: full colour
    assert 0 < image[int(round(far_mid[1])) - 1:int(round(far_mid[1])) + 2,
                     int(round(far_mid[0])) - 1:int(round(far_mid[0])) + 2, 0].max() < 200   # far edge: dimmer


def test_control_maps():
    uv, z = _cube(x0=4.0, y0=3.0)           # a long v0-v4 join (~17 px)
    edges = draw.EDGES
    em = draw.edge_map((200, 200), uv, edges, 1)
    dm = draw.depth_edge_map((200, 200), [(uv, z, edges)], 1, step_px=0.5)
    assert em.dtype == np.uint8 and set(np.unique(em)) == {0, 255}
    assert ((em > 0) == (dm > 0)).mean() > 0.99
    # Along the join v0-v4 depth runs from 4.5 to 5.5 m, perspective-correct (linear in 1/z).
    t = 0.5
    p = uv[0] + t * (uv[4] - uv[0])
    expected = 1.0 / (1 / 4.5 + t * (1 / 5.5 - 1 / 4.5))
    window = dm[int(round(p[1])) - 1:int(round(p[1])) + 2, int(round(p[0])) - 1:int(round(p[0])) + 2]
    assert np.abs(window[window > 0] - expected).min() < 0.05
    assert draw.depth_to_png16(np.array([0.0, 1.0, 300.0])).tolist() == [0, 256, 65535]
