"""Training data in feature mode: one item per annotation of `samples.h5`, features from the store.

The sampler draws an epoch of a fixed number of annotations with replacement: a source (dataset)
with probability ∝ √(its image count, counted from the data), then an annotation uniformly inside it.
Each drawn key is `(row, epoch, draw)`; the epoch and the draw number travel to the DataLoader worker
with the key, so augmentation switches on with the epoch in every worker (the reference's
`set_epoch` never reaches persistent workers, docs/differences.md), and each sample's random numbers
come from (seed, epoch, draw) alone — the same with 0 or N workers, on any rank, after a resume.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from ..errors import MocaError
from ..geometry import letterbox_arrays, padding_masks, virtual_scale
from .augment import FeatureAugment, neutral_params
from .samples import Samples


def check_features_fit(samples: Samples, reader, input_size: int, feature_channels: int, *, prepared, features,
                       network: str, channels_hint: str) -> None:
    """The feature store belongs to these samples and fits this network: one image count, one letterbox
    side (prepare's, cache-features' and the network's model.input_size) and the network's channels."""
    if len(reader) != samples.num_images:
        raise MocaError(f"{features}: has {len(reader)} feature maps, {prepared} has {samples.num_images} "
                        f"images; rerun `moca3d cache-features --prepared {prepared}`")
    sides = {"the prepared artifact's letterbox": samples.letterbox_px,
             "the features' image_size": int(reader.attrs["image_size"]), f"{network}'s model.input_size": input_size}
    if len(set(sides.values())) > 1:
        raise MocaError(f"{features}: the letterbox sides disagree ("
                        + ", ".join(f"{k} {v} px" for k, v in sides.items())
                        + "); prepare, cache-features and train must run with one model.input_size")
    if reader.shape[1] != feature_channels:
        raise MocaError(f"{features}: features have {reader.shape[1]} channels, {network} takes "
                        f"{feature_channels}; {channels_hint}")


def source_weights(dataset: np.ndarray, image_index: np.ndarray) -> dict[str, float]:
    """Sampling probability of each source, ∝ √(number of distinct images it has in these rows)."""
    names = sorted(set(dataset.tolist()))
    counts = np.array([np.unique(image_index[dataset == n]).size for n in names], dtype=np.float64)
    w = np.sqrt(counts)
    return dict(zip(names, (w / w.sum()).tolist(), strict=True))


def _seed(*parts: int) -> int:
    return int(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]).generate_state(1, np.uint64)[0] >> 1)


class EpochSampler(Sampler):
    """`epoch_length` keys `(row, epoch, draw)` per epoch over all ranks; this rank takes draw ≡ rank.

    `epoch_length` must be a multiple of `world_size` (the stage rounds it up to whole optimizer steps).
    """

    def __init__(self, dataset: np.ndarray, image_index: np.ndarray, epoch_length: int, seed: int,
                 rank: int = 0, world_size: int = 1):
        if epoch_length % world_size:
            raise ValueError(f"epoch_length {epoch_length} is not a multiple of world_size {world_size}")
        self.weights = source_weights(dataset, image_index)
        self._rows = [np.flatnonzero(dataset == name) for name in self.weights]
        self._p = np.array(list(self.weights.values()))
        self.epoch_length, self.seed, self.rank, self.world_size = epoch_length, seed, rank, world_size
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def rows(self, epoch: int) -> np.ndarray:
        """All `epoch_length` drawn rows of an epoch (every rank computes the same array)."""
        rng = np.random.default_rng(_seed(self.seed, epoch, 0x5A3))
        source = rng.choice(len(self._rows), size=self.epoch_length, p=self._p)
        pick = rng.random(self.epoch_length)
        out = np.empty(self.epoch_length, dtype=np.int64)
        for s, rows in enumerate(self._rows):
            sel = source == s
            out[sel] = rows[np.minimum((pick[sel] * rows.size).astype(np.int64), rows.size - 1)]
        return out

    def __iter__(self):
        rows = self.rows(self.epoch)
        for draw in range(self.rank, self.epoch_length, self.world_size):
            yield (int(rows[draw]), self.epoch, draw)

    def __len__(self) -> int:
        return self.epoch_length // self.world_size

    def state_dict(self) -> dict:
        return {"epoch": self.epoch, "seed": self.seed, "epoch_length": self.epoch_length}

    def load_state_dict(self, state: dict) -> None:
        self.epoch, self.seed, self.epoch_length = state["epoch"], state["seed"], state["epoch_length"]


def validation_rows(split: np.ndarray, name: str, max_samples: int, seed: int) -> np.ndarray:
    """A fixed, sorted subset of at most `max_samples` rows of split `name` (same for every epoch)."""
    rows = np.flatnonzero(split == name)
    if rows.size > max_samples:
        rng = np.random.default_rng(_seed(seed, 0x7A1))
        rows = np.sort(rng.choice(rows, size=max_samples, replace=False))
    return rows


class FeatureSamples(Dataset):
    """Items for rows of `samples`: features (C, h, w) from `features[image_index]`, the box, the
    padding mask and the targets. Keys are ints (validation: float32 features, the (512, 512) mask) or
    sampler keys (row, epoch, draw) (training: stored features, `pad_box` and the `aug_*` fields, which
    `augment.apply_batch` turns into the augmented float32 features and masks after collate).

    `features` is anything indexable by image index returning a (C, h, w) array — the store's reader,
    which opens its file lazily in each process, so this object pickles into workers.
    """

    def __init__(self, samples: Samples, features, augment: FeatureAugment | None = None, seed: int = 0):
        self.samples, self.features, self.augment, self.seed = samples, features, augment, seed
        scale, new_w, new_h, _, _ = letterbox_arrays(samples.width, samples.height, samples.letterbox_px)
        img = samples.image_index
        self._new_wh = np.stack([new_w[img], new_h[img]], 1)
        self._pads = np.rint(samples.letterbox[:, 1:3]).astype(np.int64)
        fy = samples.K[:, 1, 1].astype(np.float64)
        self._height_px = samples.height[img]
        # virtual depth per metre, H / f_y: MoCA3D-Cube's input for turning its depths into metres
        self._virtual_per_m = virtual_scale(self._height_px, fy).astype(np.float32)

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, key) -> dict:
        row, epoch, draw = (key, None, None) if isinstance(key, (int, np.integer)) else key
        s = self.samples
        (pl, pt), (nw, nh) = self._pads[row], self._new_wh[row]
        item = {
            "box_norm": torch.from_numpy(s.box_norm[row].copy()),
            "corners_norm": torch.from_numpy(s.corners_norm[row].copy()),
            "depth_virtual": torch.from_numpy(s.depth_virtual[row].copy()),
        }
        features = self.features[int(s.image_index[row])]
        if epoch is not None:
            # A training item: features as stored (float16) and the letterbox rectangle; augment.apply_batch
            # turns them into float32 maps and 512² masks for the whole batch on the training device.
            item["features"] = torch.from_numpy(np.asarray(features))
            item["pad_box"] = torch.tensor([pl, pt, nw, nh], dtype=torch.int64)
            if self.augment is not None:
                gen = torch.Generator().manual_seed(_seed(self.seed, epoch, draw))
                item = self.augment(item, epoch, gen)
            else:
                item = neutral_params(item)
        else:  # what validation metrics need; only meaningful for un-augmented items
            item["features"] = torch.from_numpy(np.asarray(features, dtype=np.float32))
            item["padding_mask"] = torch.from_numpy(padding_masks(pl, pt, nw, nh, s.letterbox_px)[0])
            item["depth_m"] = torch.from_numpy(s.depth_m[row].copy())
            item["K"] = torch.from_numpy(s.K[row].copy())
            item["letterbox"] = torch.from_numpy(s.letterbox[row].copy())
            item["bbox3d_cam"] = torch.from_numpy(s.bbox3d_cam[row].copy())
            item["height_px"] = torch.tensor(int(self._height_px[row]))
        item["virtual_per_m"] = torch.tensor(self._virtual_per_m[row])
        item["ann_id"] = torch.tensor(int(s.ann_id[row]))
        item["row"] = torch.tensor(int(row))
        return item
