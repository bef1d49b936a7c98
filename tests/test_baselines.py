"""The trivial predictors beside every model: box corners at a 1 m object's depth, and at the category's size."""

import numpy as np
from test_prepare_samples import _random_samples

from moca3d_cli.baselines import BASELINES, box_corners, category_heights_m, category_size, object_height_m


def _upright(samples, heights):
    """Give each row an axis-aligned GT box of the given heights (Omni3D vertex order: 0-3 along y)."""
    from moca3d_cli.data.synth_scenes import cuboid_corners

    samples.bbox3d_cam = np.stack([cuboid_corners([0, 0, 10], [1.0, h, 2.0], np.eye(3)) for h in heights]
                                  ).astype(np.float32)
    return samples


def test_category_size_puts_the_box_at_the_depth_of_its_category_mean_height():
    train = _upright(_random_samples(m=6, seed=1), [1.0, 3.0, 0.5, 0.7, 1.5, 1.5])
    train.category = np.array(["car", "car", "cup", "cup", "bus", "bus"])
    heights, overall = category_heights_m(train)
    assert heights.keys() == {"car", "cup", "bus"} and np.isclose(overall, 8.2 / 6)
    assert np.allclose([heights[c] for c in ("car", "cup", "bus")], [2.0, 0.6, 1.5])
    assert np.allclose(object_height_m(train), [1.0, 3.0, 0.5, 0.7, 1.5, 1.5], atol=1e-6)
    test = _random_samples(m=3, seed=2)
    test.category = np.array(["cup", "car", "sofa"])
    uv_box, z_box = box_corners(test, None, 1.0)
    uv, z = category_size(test, train, 1.0)
    assert np.allclose(uv, uv_box)                      # the same corners: only the depth changes
    assert np.allclose(z / z_box, np.array([0.6, 2.0, overall])[:, None])
    # It never reads the predicted rows' own GT boxes.
    test.bbox3d_cam = test.bbox3d_cam * 7
    assert np.allclose(category_size(test, train, 1.0)[1], z)


def test_without_recorded_categories_it_is_the_box_corner_rule():
    test, train = _random_samples(m=3, seed=2), _random_samples(m=4, seed=3)
    assert (train.category == "").all()
    assert np.allclose(category_size(test, train, 1.5)[1], box_corners(test, None, 1.5)[1])
    assert list(BASELINES) == ["box_corners", "category_size"]
