"""The renderer's category looks: a category is recognisable by its colours and pattern, and the looks
change nothing of the scenes' geometry or annotations."""

import numpy as np

from moca3d_cli.data import synth_scenes as ss


def _render(seed: int, source: str):
    src = next(s for s in ss.SOURCES if s.name == source)
    rng = np.random.default_rng([seed, 1, 0])
    return ss._render_image(rng, src, ss._Textures(seed))


def _mean_rgb(image_bgr, ids, k):
    mask = ids == k + 1
    return image_bgr[mask][:, ::-1].mean(axis=0) if mask.sum() > 200 else None


def test_every_category_has_a_look_and_objects_take_its_colours():
    assert ss.LOOKS.keys() == ss.CATEGORY_DIMS.keys()
    body, top = ss._object_colors("car", np.array([0.5, 0.5, 0.5]))
    assert np.allclose(body, ss.LOOKS["car"].body_rgb) and np.allclose(top, ss.LOOKS["car"].top_rgb)
    for u in (np.zeros(3), np.full(3, 0.999)):
        body, _ = ss._object_colors("bus", u)
        assert np.abs(body - np.array(ss.LOOKS["bus"].body_rgb)).max() <= ss.JITTER
    # Distinct categories of one source look apart more than the jitter can blur.
    for src in ss.SOURCES:
        cats = [c for c in src.categories if c != "dontcare"]
        for i, a in enumerate(cats):
            for b in cats[i + 1:]:
                la, lb = ss.LOOKS[a], ss.LOOKS[b]
                apart = np.abs(np.subtract(la.body_rgb, lb.body_rgb)).max()
                assert apart > 2 * ss.JITTER or (la.pattern, la.lines) != (lb.pattern, lb.lines), (a, b)


def test_rendered_objects_show_their_category_colour():
    seen = 0
    for seed in range(6):
        image, _, _, objects, ids = _render(seed, "SynKITTI")
        for k, obj in enumerate(objects):
            rgb = _mean_rgb(image, ids, k)
            if rgb is None or obj["category"] == "dontcare":
                continue
            # Shading scales the colour (0.45-1.2x) and patterns darken lines: compare the hue direction.
            want = np.array(ss.LOOKS[obj["category"]].body_rgb, float) + 1.0
            cos = rgb @ want / (np.linalg.norm(rgb) * np.linalg.norm(want))
            others = [np.array(ss.LOOKS[c].body_rgb, float) + 1.0 for c in ("car", "pedestrian", "truck")
                      if c != obj["category"]]
            assert cos > 0.9 or cos > max(rgb @ o / (np.linalg.norm(rgb) * np.linalg.norm(o)) for o in others)
            seen += 1
    assert seen >= 5


def test_patterns_run_between_opposite_edges_of_side_faces_only():
    face = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 4.0], [0.0, 4.0]])
    grid = ss.Look((0, 0, 0), (0, 0, 0), "grid", 2)
    segs = ss._pattern_segments(face, 0, grid)
    assert len(segs) == 4
    assert ss._pattern_segments(face, ss.TOP_FACES[0], grid) == []
    assert ss._pattern_segments(face, 0, ss.Look((0, 0, 0), (0, 0, 0), "plain", 0)) == []
    bands = ss._pattern_segments(face, 0, ss.Look((0, 0, 0), (0, 0, 0), "bands", 1))
    (p0, p1), = bands
    assert np.allclose(p0, [0, 2]) and np.allclose(p1, [10, 2])       # across the height, at mid-height
    # The end faces start along the height: the same band still runs across it.
    (q0, q1), = ss._pattern_segments(face[[0, 3, 2, 1]], ss.END_FACES[0], ss.Look((0, 0, 0), (0, 0, 0), "bands", 1))
    assert np.allclose(q0, [0, 2]) and np.allclose(q1, [10, 2])


def test_looks_leave_the_geometry_as_the_scene_seed_draws_it():
    # The colour draw takes as many random numbers as before the looks, so every pose and box is unchanged.
    _, K, size, objects, _ = _render(3, "SynSUNRGBD")
    rng = np.random.default_rng([3, 1, 0])
    src = next(s for s in ss.SOURCES if s.name == "SynSUNRGBD")
    W, H, f0 = src.cameras[int(rng.integers(len(src.cameras)))]
    assert size == (W, H) and len(objects) >= 2
