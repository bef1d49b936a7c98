"""What one run trains on and in what steps: the batch/accumulation plan, the train and val subsets of
the prepared samples (with their cached features), and the DataLoaders over them."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from ...config.train import TrainConfig
from ...console import log
from ...data.augment import FeatureAugment
from ...data.dataset import EpochSampler, FeatureSamples, check_features_fit, validation_rows
from ...data.features import FeatureReader
from ...data.samples import Samples, read_samples
from ...distributed import Dist
from ...errors import MocaError
from .train_recipe import TrainRecipe


@dataclass
class Plan:
    accum: int
    steps_per_epoch: int        # optimizer steps
    samples_per_epoch: int      # over all ranks


def plan(cfg: TrainConfig, world: int) -> Plan:
    per_step = cfg.batch_size * world
    if cfg.effective_batch_size % per_step:
        raise MocaError(f"train.effective_batch_size {cfg.effective_batch_size} is not a multiple of "
                        f"train.batch_size × world size = {cfg.batch_size} × {world}; change one of them")
    accum = cfg.effective_batch_size // per_step
    steps = max(1, math.ceil(cfg.epoch_length / cfg.effective_batch_size))
    return Plan(accum, steps, steps * cfg.effective_batch_size)


@dataclass
class Data:
    reader: FeatureReader       # open until the run ends (run_train closes it)
    train: Samples              # the train split
    val: Samples                # the fixed validation subset of the val split


def read_data(prepared: Path, features: Path, recipe: TrainRecipe, d: Dist) -> Data:
    """The train and val samples whose images have features, and the open feature store."""
    cfg = recipe.train
    samples = read_samples(prepared)
    reader = FeatureReader(features)
    try:
        check_features_fit(samples, reader, recipe.model.input_size, recipe.model.feature_channels,
                           prepared=prepared, features=features, network="the recipe",
                           channels_hint=f"set model.feature_channels={reader.shape[1]}")
        if not reader.valid.all():
            # Images the backbone failed on have no features; their annotations cannot be used.
            bad = ~reader.valid[samples.image_index]
            if d.is_main:
                log(f"train: {int(bad.sum())} samples skipped: their images have no features in {features}")
            samples = samples.select(~bad)
        src = str(prepared / "samples.h5")
        train = subset(samples, cfg, cfg.train_split, src)
        val = subset(samples, cfg, cfg.val_split, src)
        val = val.select(validation_rows(val.split, cfg.val_split, cfg.val_samples, cfg.seed))
    except BaseException:
        reader.close()
        raise
    return Data(reader, train, val)


def subset(samples, cfg: TrainConfig, split: str, source: str):
    keep = (samples.split == split) & samples.of_sources(cfg.datasets, "train.datasets", source)
    if not keep.any():
        present = sorted(set(samples.split.tolist()))
        raise MocaError(f"{source}: no samples in split '{split}' (splits present: {', '.join(present)}); "
                        f"set train.{'train' if split == cfg.train_split else 'val'}_split")
    return samples.select(keep)


def loader(dataset, batch_size: int, sampler, num_workers: int, seed: int, device: torch.device,
           drop_last: bool) -> DataLoader:
    return DataLoader(dataset, batch_size=batch_size, sampler=sampler, num_workers=num_workers,
                      persistent_workers=num_workers > 0, pin_memory=device.type == "cuda", drop_last=drop_last,
                      generator=torch.Generator().manual_seed(seed))


@dataclass
class Loaders:
    sampler: EpochSampler       # its state (epoch) is part of the resume state
    train: DataLoader
    val: DataLoader


def loaders(data: Data, recipe: TrainRecipe, batches: Plan, d: Dist, device: torch.device) -> Loaders:
    """The epoch sampler over the train split (sources balanced, sharded by rank), the augmented train
    loader, and the val loader over this rank's share of the fixed subset."""
    cfg = recipe.train
    sampler = EpochSampler(data.train.dataset, data.train.image_index, batches.samples_per_epoch, cfg.seed, d.rank,
                           d.world_size, cfg.max_annotations_per_image)
    train_set = FeatureSamples(data.train, data.reader, FeatureAugment(recipe.aug), cfg.seed)
    train = loader(train_set, cfg.batch_size, sampler, cfg.num_workers, cfg.seed + d.rank, device, drop_last=True)
    val_set = FeatureSamples(data.val, data.reader)
    val = loader(val_set, cfg.val_batch_size, list(range(d.rank, len(data.val), d.world_size)), cfg.num_workers,
                 cfg.seed, device, drop_last=False)
    return Loaders(sampler, train, val)
