"""The samples.h5 writer and reader (`moca3d_cli.data.samples`)."""

import h5py
import numpy as np
import pytest

from moca3d_cli.data.samples import ROW_FIELDS, Samples, read_samples, write_samples
from moca3d_cli.errors import MocaError


def _random_samples(m=7, n_images=3, seed=0):
    rng = np.random.default_rng(seed)
    return Samples(
        ann_id=np.arange(100, 100 + m, dtype=np.int64),
        image_index=rng.integers(0, n_images, m),
        dataset=np.array(["KITTI", "SUNRGBD"] * m)[:m],
        split=np.array(["train", "test", "val"] * m)[:m],
        corners_norm=rng.random((m, 8, 2), dtype=np.float32),
        box_norm=rng.random((m, 4), dtype=np.float32),
        depth_virtual=rng.random((m, 8), dtype=np.float32) + 0.1,
        depth_m=rng.random((m, 8), dtype=np.float32) + 0.1,
        K=np.concatenate([rng.random((m, 2, 3), dtype=np.float32) + 0.5, np.tile(np.float32([[0, 0, 1]]), (m, 1, 1))],
                         axis=1),
        bbox3d_cam=rng.random((m, 8, 3), dtype=np.float32),
        corner_order=np.tile(np.arange(8, dtype=np.int8), (m, 1)),
        letterbox=rng.random((m, 4), dtype=np.float32) + 0.1,
        box_px=rng.random((m, 4), dtype=np.float32),
        box_source=np.array(["annotated"] * m),
        file_path=np.array([f"KITTI/img_{i}.jpg" for i in range(n_images)]),
        width=np.full(n_images, 1242), height=np.full(n_images, 375),
        image_id=np.arange(n_images, dtype=np.int64) + 10,
        images_root="/data/root", letterbox_px=512,
    )


def test_round_trip_and_split(tmp_path):
    s = _random_samples()
    write_samples(tmp_path / "samples.h5", s)
    back = read_samples(tmp_path / "samples.h5")
    assert back.images_root == "/data/root" and len(back) == len(s)
    for name, (dtype, _shape) in ROW_FIELDS.items():
        np.testing.assert_array_equal(getattr(back, name), getattr(s, name))
        if dtype is not str:
            assert getattr(back, name).dtype == dtype
    np.testing.assert_array_equal(back.file_path, s.file_path)
    test = read_samples(tmp_path / "samples.h5", split="test")
    assert set(test.split) == {"test"} and test.num_images == s.num_images
    assert test.image_path(0).as_posix().startswith("/data/root/KITTI/img_")


def test_select_keeps_image_table():
    s = _random_samples()
    sub = s.select([4, 1])
    np.testing.assert_array_equal(sub.ann_id, [104, 101])
    assert sub.num_images == 3 and sub.corners_norm.shape == (2, 8, 2)


def test_errors_are_one_line(tmp_path):
    with pytest.raises(MocaError, match="not found"):
        read_samples(tmp_path / "nope.h5")
    (tmp_path / "bad.h5").write_text("not hdf5")
    with pytest.raises(MocaError, match="not a readable HDF5"):
        read_samples(tmp_path / "bad.h5")
    write_samples(tmp_path / "s.h5", _random_samples())
    with pytest.raises(MocaError, match="splits present"):
        read_samples(tmp_path / "s.h5", split="nosuch")
    with pytest.raises(MocaError, match="incomplete artifact"):
        read_samples(tmp_path)


def _edit(path, name, change):
    with h5py.File(path, "r+") as f:
        values = f[name][...]
        del f[name]
        f.create_dataset(name, data=change(values))


@pytest.mark.parametrize("name, change, message", [
    ("bbox3d_cam", lambda a: np.where(np.arange(len(a))[:, None, None] == 3, np.nan, a), "'bbox3d_cam' row 3"),
    ("K", lambda a: np.where(np.arange(len(a))[:, None, None] == 2, np.nan, a), "'K' row 2"),
    ("K", lambda a: np.where(np.arange(len(a))[:, None, None] == 4, 0, a).astype(np.float32), "'K' row 4"),
    ("corners_norm", lambda a: np.where(np.arange(len(a))[:, None, None] == 1, np.inf, a), "'corners_norm' row 1"),
    ("depth_m", lambda a: np.where(np.arange(len(a))[:, None] == 5, -5, a).astype(np.float32), "'depth_m' row 5"),
    ("depth_m", lambda a: (a * 100).astype(np.int16), "'depth_m' is stored as int16"),
    ("K", lambda a: a.astype(np.int32), "'K' is stored as int32"),
])
def test_values_no_prepare_writes_are_one_line_naming_field_and_row(tmp_path, name, change, message):
    """NaN in samples.h5 crashed eval's drawing (ValueError: cannot convert float NaN to integer); depth_m as
    int16 or a GT depth of -5 m scored 14,086 % and 21,890 % with exit 0."""
    path = tmp_path / "samples.h5"
    write_samples(path, _random_samples())
    _edit(path, name, change)
    with pytest.raises(MocaError) as caught:
        read_samples(path)
    assert message in str(caught.value) and "\n" not in str(caught.value), caught.value
