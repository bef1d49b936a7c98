"""Training building blocks: sampler, schedule, EMA, AMP choice."""

import math

import numpy as np
import pytest
import torch
from recipes import model_config
from torch import nn

from moca3d_cli.data.dataset import EpochSampler, source_weights, validation_rows
from moca3d_cli.stages.train.optim import ModelEma, WarmupCosine, build_scheduler, resolve_amp


def _table():
    # Source A: 4 images with 100 annotations; B: 10 images with 10 annotations.
    dataset = np.array(["A"] * 100 + ["B"] * 10)
    image_index = np.concatenate([np.arange(100) % 4, 4 + np.arange(10)])
    return dataset, image_index


def test_source_weights_from_image_counts():
    dataset, image_index = _table()
    w = source_weights(dataset, image_index)
    assert math.isclose(w["A"], 2 / (2 + math.sqrt(10))) and math.isclose(w["B"], math.sqrt(10) / (2 + math.sqrt(10)))


def test_sampler_balances_sources_and_is_uniform_within():
    dataset, image_index = _table()
    s = EpochSampler(dataset, image_index, epoch_length=20000, seed=3)
    rows = np.array([k[0] for k in s])
    frac_b = (rows >= 100).mean()
    assert abs(frac_b - source_weights(dataset, image_index)["B"]) < 0.02
    counts_b = np.bincount(rows[rows >= 100] - 100, minlength=10)
    assert counts_b.min() > 0.8 * counts_b.mean()
    assert len(s) == 20000


def test_sampler_deterministic_epochs_and_ranks_partition():
    dataset, image_index = _table()
    a = list(EpochSampler(dataset, image_index, 64, seed=1))
    b = list(EpochSampler(dataset, image_index, 64, seed=1))
    assert a == b
    s = EpochSampler(dataset, image_index, 64, seed=1)
    s.set_epoch(1)
    assert [k[0] for k in s] != [k[0] for k in a] and all(k[1] == 1 for k in s)
    r0 = list(EpochSampler(dataset, image_index, 64, seed=1, rank=0, world_size=2))
    r1 = list(EpochSampler(dataset, image_index, 64, seed=1, rank=1, world_size=2))
    assert len(r0) == len(r1) == 32
    assert sorted(r0 + r1, key=lambda k: k[2]) == a          # the two shards are the one-process epoch
    with pytest.raises(ValueError):
        EpochSampler(dataset, image_index, 63, seed=1, world_size=2)


def test_validation_rows_fixed_subset():
    split = np.array(["train", "val"] * 50)
    a = validation_rows(split, "val", 10, seed=0)
    assert np.array_equal(a, validation_rows(split, "val", 10, seed=0))
    assert len(a) == 10 and (split[a] == "val").all() and np.all(np.diff(a) > 0)
    assert len(validation_rows(split, "val", 1000, seed=0)) == 50


def test_schedule_per_optimizer_step():
    f = WarmupCosine(steps_per_epoch=100, warmup_epochs=5, epochs=120)
    assert f(0) == 0.0
    assert math.isclose(f(100), 0.2)            # the reference (half speed) is at 0.0999 here
    assert math.isclose(f(500), 1.0)
    assert math.isclose(f(500 + 115 * 50), 0.5, abs_tol=1e-9)
    assert f(120 * 100) < 1e-12                 # the reference ends at 0.535
    model = nn.Linear(2, 2)
    opt = torch.optim.AdamW(model.parameters(), lr=1.0)
    sched = build_scheduler(opt, 10, 1, 4)
    for _ in range(10):
        opt.step()
        sched.step()
    assert math.isclose(opt.param_groups[0]["lr"], 1.0)
    state = sched.state_dict()
    sched2 = build_scheduler(torch.optim.AdamW(model.parameters(), lr=1.0), 10, 1, 4)
    sched2.load_state_dict(state)
    assert sched2.last_epoch == 10


def test_ema_tracks_params_and_bn_buffers():
    model = nn.Sequential(nn.Linear(3, 4), nn.BatchNorm1d(4))
    ema = ModelEma(model, decay=0.5)
    with torch.no_grad():
        model[0].weight.add_(1.0)
    model.train()
    model(torch.randn(8, 3) + 5)            # moves running_mean, bumps num_batches_tracked
    before = ema.module[0].weight.clone()
    ema.update(model)
    assert torch.allclose(ema.module[0].weight, 0.5 * before + 0.5 * model[0].weight)
    assert torch.allclose(ema.module[1].running_mean, 0.5 * model[1].running_mean)
    assert ema.module[1].num_batches_tracked == 1
    assert not any(p.requires_grad for p in ema.module.parameters())


def test_amp_choice(capsys):
    cpu = torch.device("cpu")
    assert resolve_amp("auto", cpu).dtype is None
    assert resolve_amp("bf16", cpu).dtype is torch.bfloat16
    assert capsys.readouterr().out == ""
    # the reference recipe's fp16 on a laptop: fp32, no scaler, and one line saying so
    fp16 = resolve_amp("fp16", cpu)
    assert fp16.dtype is None and not fp16.needs_scaler and not fp16.scaler().is_enabled()
    said = capsys.readouterr()
    assert len((said.out + said.err).strip().splitlines()) == 1 and "train.amp=fp16" in said.out + said.err
    assert not resolve_amp("auto", cpu).scaler().is_enabled()
    assert resolve_amp("fp16", torch.device("cuda")).needs_scaler         # on a GPU fp16 stays as asked


def test_param_groups_match_the_reference_table(reference):
    import json

    from moca3d_cli.model import build_model
    from moca3d_cli.stages.train.optim import param_groups

    ref = json.loads((reference / "official_state_dict.json").read_text())["optimizer_param_groups_tools_train_py"]
    groups = param_groups(build_model(model_config()), 2e-4, 0.02, {"transformer_decoder": 1.5, "box_embedding": 2.0},
                          ["position_encoding", "box_embedding"])
    assert len(groups) == len(ref) == 5
    for g, r in zip(groups, ref, strict=True):
        assert g["names"] == r["names"]
        assert g["weight_decay"] == r["weight_decay"] and g["lr_scale"] == r["lr_scale"]
        assert math.isclose(g["lr"], r["lr"])
        assert sum(p.numel() for p in g["params"]) == r["num_elements"]
