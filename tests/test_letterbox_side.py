"""The letterbox side is one recipe key (model.input_size): a smaller frame is one override that runs
synth -> prepare -> cache-features -> train -> eval, and stages made for different sides refuse each other."""

import json

import h5py
import pytest

from moca3d_cli.cli import main
from moca3d_cli.data.samples import read_samples
from moca3d_cli.data.synth_scenes import SynthConfig, write_synth
from moca3d_cli.model.random_backbone import make_random_original_checkpoint

SIDE = "model.input_size=256"
SHORT = ["model.feature_channels=32", "train.epochs=1", "train.epoch_length=16", "train.batch_size=4",
         "train.effective_batch_size=4", "train.val_samples=8"]


@pytest.fixture(scope="module")
def small_frame(tmp_path_factory, one_thread):
    root = tmp_path_factory.mktemp("side256")
    synth, prepared, features = root / "synth", root / "prepared", root / "features"
    write_synth(SynthConfig(images=24, seed=3), synth)
    assert main(["-q", "prepare", "--omni3d", str(synth / "Omni3D"), "--images-root", str(synth), "--out",
                 str(prepared), "--recipe", "demo", SIDE]) == 0
    backbone = make_random_original_checkpoint(root / "tiny.pth", embed_dim=32, depth=1, num_heads=2, seed=0)
    assert main(["-q", "cache-features", "--prepared", str(prepared), "--backbone", str(backbone), "--out",
                 str(features), "--device", "cpu", "features.num_workers=0"]) == 0
    return root, prepared, features


def test_a_smaller_frame_runs_end_to_end(small_frame):
    root, prepared, features = small_frame
    assert read_samples(prepared).letterbox_px == 256
    with h5py.File(features / "features.h5") as f:
        assert f.attrs["image_size"] == 256 and list(f["features"].shape[2:]) == [16, 16]
    run = root / "train"
    assert main(["-q", "train", "--prepared", str(prepared), "--features", str(features), "--out", str(run),
                 "--recipe", "demo", "--device", "cpu", SIDE, *SHORT]) == 0
    out = root / "eval"
    assert main(["-q", "eval", "--prepared", str(prepared), "--features", str(features), "--out", str(out),
                 "--checkpoint", str(run / "checkpoints" / "best.safetensors"), "--recipe", "demo",
                 "--device", "cpu", "eval.num_workers=0"]) == 0
    pooled = json.loads((out / "metrics.json").read_text())
    assert pooled  # scored: the metrics of a 1-epoch model are not the point, that every stage agreed is


def test_stages_made_for_other_sides_refuse_each_other(small_frame, capsys):
    root, prepared, features = small_frame
    # a 512 network on 256 features and targets: one line at load, before any step
    assert main(["train", "--prepared", str(prepared), "--features", str(features), "--out", str(root / "bad"),
                 "--recipe", "demo", "--device", "cpu", "model.input_size=512", *SHORT]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "letterbox sides disagree" in err and "256" in err and "512" in err
    assert not (root / "bad" / "checkpoints").exists()


def test_the_area_rule_keeps_the_same_annotations_at_every_side(small_frame, tmp_path):
    # min_area_px is measured in the paper's 512 frame: a model run at 256 trains and is scored on the same boxes.
    root, prepared, _ = small_frame
    at512 = tmp_path / "prepared512"
    assert main(["-q", "prepare", "--omni3d", str(root / "synth" / "Omni3D"), "--images-root", str(root / "synth"),
                 "--out", str(at512), "--recipe", "demo", "model.input_size=512"]) == 0
    small, large = read_samples(prepared), read_samples(at512)
    assert large.letterbox_px == 512 and sorted(small.ann_id) == sorted(large.ann_id) and len(small) > 0
