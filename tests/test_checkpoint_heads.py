"""A checkpoint that records no config cannot tell its attention head count: it is never guessed."""
import json

import pytest
import torch
from recipes import model_config

from moca3d_cli.cli import main
from moca3d_cli.errors import MocaError
from moca3d_cli.model import build_model, load_model

# d_model 48 divides by the paper's 6 heads too, so a guess would load without complaint
TWO_HEADS = dict(d_model=48, nhead=2, encoder_layers=1, decoder_layers=1, dim_feedforward=64)


def _plain_state_dict(path, channels=32):
    torch.manual_seed(0)
    model = build_model(model_config(feature_channels=channels, **TWO_HEADS)).eval()
    torch.save(model.state_dict(), path)
    return model


def test_plain_state_dict_of_another_size_needs_its_head_count(tmp_path, one_thread):
    original = _plain_state_dict(tmp_path / "plain.pth")
    with pytest.raises(MocaError, match="pass model.nhead=N"):
        load_model(tmp_path / "plain.pth")
    loaded = load_model(tmp_path / "plain.pth", nhead=2)
    features = torch.randn(1, 32, 32, 32)
    box = torch.tensor([[0.3, 0.3, 0.6, 0.7]])
    mask = torch.zeros(1, 512, 512, dtype=torch.bool)
    with torch.no_grad():
        torch.testing.assert_close(loaded(features, box, mask)["corners_px"],
                                   original(features, box, mask)["corners_px"], rtol=0, atol=1e-4)


def test_eval_takes_model_nhead_for_such_a_checkpoint(small_pipeline, tmp_path, capsys, one_thread):
    p = small_pipeline
    ckpt = tmp_path / "plain.pth"
    _plain_state_dict(ckpt, p.channels)
    args = ["eval", "--checkpoint", str(ckpt), "--features", str(p.features), "--prepared", str(p.prepared)]
    assert main(["--quiet", *args, "--out", str(tmp_path / "a")]) == 1
    assert "pass model.nhead=N" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()
    assert main(["--quiet", *args, "--out", str(tmp_path / "b"), "model.nhead=2"]) == 0
    assert json.loads((tmp_path / "b" / "metrics.json").read_text())["total"]["n"] > 0
    assert main(["--quiet", *args, "--out", str(tmp_path / "c"), "model.d_model=64"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "only model.nhead" in err[0]


@pytest.mark.parametrize("dtype", [torch.int32, torch.int64, torch.bool])
def test_a_float_weight_stored_as_an_integer_is_refused(tmp_path, one_thread, dtype):
    """`box_embedding.id_embed.weight` as int32 loaded truncated before (exit 0, corner 0 moved 10 px)."""
    from safetensors.torch import save_file

    from moca3d_cli.model import save_checkpoint

    cfg = model_config(feature_channels=32, **TWO_HEADS)
    torch.manual_seed(0)
    good = save_checkpoint(tmp_path / "good.safetensors", build_model(cfg).eval(), cfg)
    from safetensors import safe_open
    with safe_open(str(good), framework="pt") as f:
        state, meta = {k: f.get_tensor(k) for k in f.keys()}, f.metadata()
    key = next(k for k in state if k.startswith("box_embedding.") and k.endswith("weight"))
    state[key] = (state[key] * 100).to(dtype)
    save_file(state, str(tmp_path / "bad.safetensors"), metadata=meta)
    with pytest.raises(MocaError, match=f"key '{key}' is stored as {str(dtype).removeprefix('torch.')}"):
        load_model(tmp_path / "bad.safetensors")
    state[key] = state[key].to(torch.float16)             # another float precision is the same weight
    save_file(state, str(tmp_path / "half.safetensors"), metadata=meta)
    load_model(tmp_path / "half.safetensors")
