"""Feature-space augmentation: features and labels must move together."""

import numpy as np
import torch
from oracles import hflip
from recipes import letterbox_px, section

from moca3d_cli.config.train import AugConfig
from moca3d_cli.data.augment import (
    FeatureAugment,
    apply_batch,
    augment_sample,
    box_jitter,
    rotate,
    rotate_points,
)
from moca3d_cli.geometry import canonical_order, letterbox

GRID = 32


def _blob_map(center_norm, channels=3, sigma_cells=1.2):
    """A feature map with a Gaussian blob whose centre is at a normalised frame point."""
    ys, xs = torch.meshgrid(torch.arange(GRID) + 0.5, torch.arange(GRID) + 0.5, indexing="ij")
    cx, cy = center_norm[0] * GRID, center_norm[1] * GRID
    blob = torch.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * sigma_cells ** 2))
    return blob[None].repeat(channels, 1, 1)


def _centroid_norm(fmap):
    m = fmap[0].clamp(min=0)
    ys, xs = torch.meshgrid(torch.arange(GRID) + 0.5, torch.arange(GRID) + 0.5, indexing="ij")
    return torch.stack([(m * xs).sum() / m.sum(), (m * ys).sum() / m.sum()]) / GRID


def _sample(corner_at=(0.8, 0.25)):
    corners = torch.tensor([[0.30, 0.70], [0.45, 0.72], [0.60, 0.71], [0.75, 0.69],
                            [0.32, 0.40], [0.47, 0.42], [0.62, 0.41], [0.77, 0.39]])
    corners[7] = torch.tensor(corner_at)            # the top-right corner carries the blob
    order = torch.as_tensor(canonical_order(corners.numpy()))
    corners = corners[order]
    lb = letterbox(640, 480, letterbox_px())
    return {
        "features": _blob_map(corner_at),
        "padding_mask": torch.as_tensor(lb.padding_mask()),
        "pad_box": torch.tensor([lb.pad_left, lb.pad_top, lb.new_w, lb.new_h]),
        "corners_norm": corners,
        "depth_virtual": torch.arange(8, dtype=torch.float32) + 10.0,
        "box_norm": torch.tensor([0.28, 0.22, 0.82, 0.74]),
    }


def _blob_corner(sample):
    """Index of the label corner nearest the feature blob."""
    c = _centroid_norm(sample["features"])
    return int(torch.linalg.norm(sample["corners_norm"] - c, dim=1).argmin()), c


def test_rotation_moves_labels_with_features():
    base = _sample()
    i0, _ = _blob_corner(base)
    depth_of_blob = base["depth_virtual"][i0]
    for angle in (10.0, -10.0, 7.0):
        out = rotate(base, angle)
        i, c = _blob_corner(out)
        err = float(torch.linalg.norm(out["corners_norm"][i] - c))
        assert err < 0.01, f"label and feature blob apart by {err:.4f} at {angle}°"
        assert out["depth_virtual"][i] == depth_of_blob        # the depth follows its corner
        # Turning the labels the other way (the reference's bug) would leave them ~2θ·r apart.
        wrong = rotate_points(base["corners_norm"][i0], -angle)
        assert float(torch.linalg.norm(wrong - c)) > 0.05
        # Counter-clockwise on screen for a positive angle: a point right of centre goes up.
        if angle > 0:
            assert c[1] < 0.25


def test_rotation_keeps_canonical_order_and_box_hull():
    out = rotate(_sample(), 10.0)
    order = canonical_order(out["corners_norm"].numpy())
    assert np.array_equal(order, np.arange(8))
    b = out["box_norm"]
    assert 0 <= b[0] < b[2] <= 1 and 0 <= b[1] < b[3] <= 1
    # The hull contains the turned box corners.
    pts = rotate_points(torch.tensor([[0.28, 0.22], [0.82, 0.74]]), 10.0)
    assert (pts[:, 0] >= b[0] - 1e-6).all() and (pts[:, 0] <= b[2] + 1e-6).all()


def test_rotation_of_padding_mask_nearest_with_padding_fill():
    base = _sample()
    out = rotate(base, 10.0)
    mask = out["padding_mask"]
    assert mask.dtype == torch.bool and mask.shape == (512, 512)
    # Corners of the frame come from outside it -> padding; the centre stays valid.
    assert mask[0, 0] and mask[-1, -1] and not mask[256, 256]
    # A pixel that is valid after the turn maps back into the valid area before it.
    lb = letterbox(640, 480, letterbox_px())
    ys, xs = torch.nonzero(~mask, as_tuple=True)
    pts = (torch.stack([xs, ys], 1).float() + 0.5) / 512
    back = rotate_points(pts, -10.0) * 512
    inside = (back[:, 1] >= lb.pad_top - 1) & (back[:, 1] <= lb.pad_top + lb.new_h + 1)
    assert inside.float().mean() > 0.999
    # The valid area is about the same size (nearest keeps it; no shrinkage beyond frame clipping).
    assert abs(float((~mask).float().mean()) - float((~base["padding_mask"]).float().mean())) < 0.1
    # Zero turn is the identity.
    same = rotate(base, 0.0)
    assert torch.equal(same["padding_mask"], base["padding_mask"])
    assert torch.allclose(same["features"], base["features"], atol=1e-5)


def test_flip_mirrors_features_labels_and_box():
    base = _sample()
    i0, _ = _blob_corner(base)
    out = hflip(base)
    i, c = _blob_corner(out)
    assert float(torch.linalg.norm(out["corners_norm"][i] - c)) < 0.01
    assert out["depth_virtual"][i] == base["depth_virtual"][i0]
    assert np.array_equal(canonical_order(out["corners_norm"].numpy()), np.arange(8))
    assert torch.allclose(out["box_norm"], torch.tensor([1 - 0.82, 0.22, 1 - 0.28, 0.74]))
    assert torch.equal(out["padding_mask"], base["padding_mask"].flip(-1))
    back = hflip(out)
    for k in base:
        assert torch.allclose(back[k].float(), base[k].float()), k


def test_jitter_keeps_a_valid_box():
    g = torch.Generator().manual_seed(0)
    s = {"box_norm": torch.tensor([0.0, 0.5, 0.01, 1.0])}
    for _ in range(50):
        b = box_jitter(s, 0.05, g)["box_norm"]
        assert (b >= 0).all() and (b <= 1).all() and b[0] <= b[2] and b[1] <= b[3]


def _worker_item(sample):
    """What a DataLoader worker starts from: stored float16 features and the letterbox rectangle."""
    return {k: v for k, v in sample.items() if k != "padding_mask"} | {"features": sample["features"].half()}


def test_noise_and_jitter_only_from_start_epoch_and_reproducible():
    aug = FeatureAugment(section("aug", AugConfig, flip_prob=0.0, rotation_deg=0.0))
    base = _sample()
    item = _worker_item(base)
    clean = item["features"].float()
    early = augment_sample(aug, item, 4, torch.Generator().manual_seed(1))
    late = augment_sample(aug, item, 5, torch.Generator().manual_seed(1))
    again = augment_sample(aug, item, 5, torch.Generator().manual_seed(1))
    assert early["features"].dtype == torch.float32 and torch.equal(early["features"], clean)
    assert torch.equal(early["box_norm"], base["box_norm"])
    assert torch.equal(early["padding_mask"], base["padding_mask"])
    noise = late["features"] - clean
    assert 0.005 < float(noise.std()) < 0.015
    assert not torch.equal(late["box_norm"], base["box_norm"])
    assert torch.equal(late["features"], again["features"]) and torch.equal(late["box_norm"], again["box_norm"])
    other = augment_sample(aug, item, 5, torch.Generator().manual_seed(2))
    assert not torch.equal(other["features"], late["features"])     # the noise follows the sample's seed
    assert not any(k.startswith("aug_") or k == "pad_box" for k in late)


def test_flip_probability():
    aug = FeatureAugment(section("aug", AugConfig, flip_prob=0.4, rotation_deg=0.0))
    base = _sample()
    flips = sum(not torch.equal(aug(base, 0, torch.Generator().manual_seed(s))["box_norm"], base["box_norm"])
                for s in range(400))
    assert abs(flips / 400 - 0.4) < 0.08


def test_split_augmentation_moves_labels_with_features():
    """Labels augmented in the worker, features and mask in the batched step: the blob stays on its corner."""
    aug = FeatureAugment(section("aug", AugConfig, flip_prob=0.5, rotation_deg=10.0, noise_start_epoch=99))
    base = _sample()
    i0, _ = _blob_corner(base)
    seen = set()
    for seed in range(12):
        out = augment_sample(aug, _worker_item(base), 0, torch.Generator().manual_seed(seed))
        i, c = _blob_corner(out)
        err = float(torch.linalg.norm(out["corners_norm"][i] - c))
        assert err < 0.01, f"seed {seed}: label and feature blob apart by {err:.4f}"
        assert out["depth_virtual"][i] == base["depth_virtual"][i0]
        assert out["padding_mask"].shape == (512, 512) and out["padding_mask"].dtype == torch.bool
        seen.add(bool(out["corners_norm"][:, 0].mean() < 0.5))          # mirrored or not
    assert seen == {True, False}


def test_batched_step_equals_per_sample_rotate_and_flip():
    """One grid_sample over a batch (flip folded into θ) = rotate then hflip of each sample; the
    512² masks are exactly the per-sample nearest rotation of the letterbox mask."""
    aug = FeatureAugment(section("aug", AugConfig, flip_prob=0.5, rotation_deg=10.0, noise_start_epoch=99))
    rng = torch.Generator().manual_seed(0)
    items, refs = [], []
    for k, (w, h) in enumerate([(640, 480), (480, 640), (500, 500), (1000, 300), (640, 480), (333, 777)]):
        lb = letterbox(w, h, letterbox_px())
        s = {"features": torch.randn(6, GRID, GRID, generator=rng).half(),
             "padding_mask": torch.as_tensor(lb.padding_mask()),
             "pad_box": torch.tensor([lb.pad_left, lb.pad_top, lb.new_w, lb.new_h]),
             "corners_norm": _sample()["corners_norm"], "depth_virtual": torch.arange(8.0),
             "box_norm": torch.tensor([0.28, 0.22, 0.82, 0.74])}
        item = aug(_worker_item(s), 0, torch.Generator().manual_seed(k))
        ref = {**s, "features": s["features"].float()}
        if bool(item["aug_rotate"]):
            ref = rotate(ref, float(item["aug_angle"]))
        if bool(item["aug_flip"]):
            ref = hflip(ref)
        items.append(item)
        refs.append(ref)
    assert {bool(i["aug_flip"]) for i in items} == {True, False}
    batch = apply_batch(torch.utils.data.default_collate(items))
    for j, ref in enumerate(refs):
        assert torch.allclose(batch["features"][j], ref["features"], atol=1e-6), j
        assert torch.equal(batch["padding_mask"][j], ref["padding_mask"]), j
        for k in ("corners_norm", "depth_virtual", "box_norm"):
            assert torch.allclose(batch[k][j], ref[k], atol=1e-6), (j, k)


def test_batched_step_without_rotation_builds_the_letterbox_mask():
    aug = FeatureAugment(section("aug", AugConfig, enabled=False))
    base = _sample()
    out = augment_sample(aug, _worker_item(base), 7, torch.Generator().manual_seed(0))
    assert torch.equal(out["padding_mask"], base["padding_mask"])
    assert torch.equal(out["features"], base["features"].half().float())
    assert torch.equal(out["box_norm"], base["box_norm"])


def test_batched_step_on_a_mixed_batch():
    """Items with and without rotation/noise in one batch each get exactly their own treatment."""
    on = FeatureAugment(section("aug", AugConfig, flip_prob=1.0, rotation_deg=10.0, noise_start_epoch=0))
    off = FeatureAugment(section("aug", AugConfig, enabled=False))
    base = _worker_item(_sample())
    items = [on(base, 0, torch.Generator().manual_seed(3)), off(base, 0, torch.Generator().manual_seed(3))]
    batch = apply_batch(torch.utils.data.default_collate(items))
    alone = [apply_batch({k: v[None] for k, v in i.items()}) for i in items]
    for j in range(2):
        assert torch.equal(batch["features"][j], alone[j]["features"][0]), j
        assert torch.equal(batch["padding_mask"][j], alone[j]["padding_mask"][0]), j
    assert torch.equal(batch["features"][1], base["features"].float())
    assert not torch.equal(batch["padding_mask"][0], batch["padding_mask"][1])


def test_cpu_thread_split_equals_one_batched_call():
    """On a CPU apply_batch works sample by sample over threads; that must not change any value."""
    aug = FeatureAugment(section("aug", AugConfig, flip_prob=0.5, rotation_deg=10.0, noise_start_epoch=0))
    base = _worker_item(_sample())
    batch = torch.utils.data.default_collate([aug(base, 0, torch.Generator().manual_seed(s)) for s in range(4)])
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        single = apply_batch(batch)                     # one whole-batch pass
        torch.set_num_threads(2)
        split = apply_batch(batch)                      # one task per sample
    finally:
        torch.set_num_threads(before)
    assert torch.equal(single["features"], split["features"])
    assert torch.equal(single["padding_mask"], split["padding_mask"])
