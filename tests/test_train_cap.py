"""train.max_annotations_per_image (the reference's feature-training `--max-cap`): per epoch at most
that many annotations of one image are drawn, a new random subset each epoch; the reference recipe
sets 4 and fp16 with a GradScaler."""

import numpy as np
import pytest
from recipes import section

from moca3d_cli.config.train import TrainConfig
from moca3d_cli.data.dataset import EpochSampler
from moca3d_cli.errors import MocaError
from moca3d_cli.stages.train.train_recipe import load_recipe


def _crowded():
    # image 0 holds 40 annotations, images 1..20 one each; one source
    image_index = np.concatenate([np.zeros(40, np.int64), np.arange(1, 21)])
    return np.full(image_index.size, "A"), image_index


def test_cap_limits_each_image_per_epoch_and_changes_the_subset():
    dataset, image_index = _crowded()
    free = EpochSampler(dataset, image_index, 6000, seed=0)
    capped = EpochSampler(dataset, image_index, 6000, seed=0, max_per_image=4)
    free_rows = np.array([k[0] for k in free])
    rows = np.array([k[0] for k in capped])
    assert (image_index[free_rows] == 0).mean() > 0.55                   # 40 of 60 annotations
    assert len(set(rows[image_index[rows] == 0].tolist())) == 4           # only 4 of image 0's this epoch
    assert abs((image_index[rows] == 0).mean() - 4 / 24) < 0.03
    capped.set_epoch(1)
    again = np.array([k[0] for k in capped])
    assert set(again[image_index[again] == 0].tolist()) != set(rows[image_index[rows] == 0].tolist())
    assert set(again[image_index[again] > 0].tolist()) == set(range(40, 60))
    # no cap: the draws are those of a sampler without the option (same seed, same epoch)
    assert free_rows.tolist() == [k[0] for k in EpochSampler(dataset, image_index, 6000, seed=0, max_per_image=None)]


def test_reference_recipe_and_range_check():
    ref = load_recipe("omni3d_paper_reference")
    assert ref.train.max_annotations_per_image == 4 and ref.train.amp == "fp16"
    assert load_recipe("omni3d_paper").train.max_annotations_per_image is None
    for bad in (0, -1, 2.5, True):
        with pytest.raises(MocaError, match="train.max_annotations_per_image"):
            section("train", TrainConfig, max_annotations_per_image=bad).validate()
