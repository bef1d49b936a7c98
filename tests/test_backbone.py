"""DINOv3 loading: both checkpoint formats reproduce the original implementation; loading is strict."""

import json
import shutil

import pytest
import torch
from safetensors.torch import load_file, save_file

from moca3d_cli.artifacts import sha256_file
from moca3d_cli.errors import MocaError
from moca3d_cli.model.backbone import load_backbone
from moca3d_cli.model.dinov3_checkpoint import convert_original
from moca3d_cli.model.random_backbone import make_random_original_checkpoint

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def tiny_io(reference):
    return load_file(reference / "backbones" / "dinov3_tiny_io.safetensors")


def _expected_grid(io):
    patches = io["x_norm_patchtokens"]                   # (2, 24, 64), row-major over the 4x6 grid
    return patches.transpose(1, 2).reshape(2, 64, 4, 6)


@pytest.mark.parametrize("name", ["dinov3_tiny_original.pth", "dinov3_tiny_hf"])
def test_both_formats_reproduce_the_original_outputs(reference, tiny_io, name):
    path = reference / "backbones" / name
    backbone = load_backbone(path, device="cpu")
    out = backbone.features(tiny_io["input"])
    assert out.shape == (2, 64, 4, 6) and out.dtype == torch.float32
    torch.testing.assert_close(out, _expected_grid(tiny_io), atol=1e-5, rtol=0)
    assert backbone.embed_dim == 64 and backbone.model.config.num_attention_heads == 2
    weights = path if path.is_file() else path / "model.safetensors"
    assert backbone.checkpoint_sha256 == sha256_file(weights)


def test_frozen_and_eval_even_after_train(reference, tiny_io):
    backbone = load_backbone(reference / "backbones" / "dinov3_tiny_original.pth", device="cpu")
    parent = torch.nn.Sequential(backbone)
    parent.train()
    assert not backbone.training and not backbone.model.training
    assert not any(p.requires_grad for p in backbone.parameters())
    torch.testing.assert_close(backbone.features(tiny_io["input"]), _expected_grid(tiny_io), atol=1e-5, rtol=0)


def test_random_original_checkpoint_matches_the_fixture_layout(tmp_path, reference):
    fixture = torch.load(reference / "backbones" / "dinov3_tiny_original.pth", weights_only=True)
    made = torch.load(make_random_original_checkpoint(tmp_path / "tiny.pth"), weights_only=True)
    assert list(made) == list(fixture)
    assert all(made[k].shape == fixture[k].shape for k in fixture)
    torch.testing.assert_close(made["rope_embed.periods"], fixture["rope_embed.periods"])


@pytest.mark.parametrize("heads,ffn,registers", [(4, "mlp", 4), (3, "swiglu", 0), (1, "mlp", 2)])
def test_architecture_read_from_the_checkpoint(tmp_path, heads, ffn, registers):
    dim = 96 if heads == 3 else 64
    path = make_random_original_checkpoint(tmp_path / "m.pth", embed_dim=dim, depth=3, num_heads=heads, ffn=ffn,
                                           num_register_tokens=registers, seed=1)
    backbone = load_backbone(path, device="cpu")
    c = backbone.model.config
    assert (c.hidden_size, c.num_hidden_layers, c.num_attention_heads) == (dim, 3, heads)
    assert (c.num_register_tokens, c.use_gated_mlp, c.key_bias, c.rope_theta) == (registers, ffn == "swiglu", False,
                                                                                   100.0)
    out = backbone.features(torch.randn(1, 3, 32, 64))
    assert out.shape == (1, dim, 2, 4) and torch.isfinite(out).all()


def test_k_bias_is_masked(tmp_path, reference, tiny_io):
    # Dropping the mask would add the (large) k bias back; the converted k_proj must have no bias.
    sd = torch.load(reference / "backbones" / "dinov3_tiny_original.pth", weights_only=True)
    state, kw, _ = convert_original(sd)
    assert kw["key_bias"] is False and not any(k.endswith("k_proj.bias") for k in state)
    del sd["blocks.0.attn.qkv.bias_mask"], sd["blocks.1.attn.qkv.bias_mask"]
    torch.save(sd, tmp_path / "unmasked.pth")
    unmasked = load_backbone(tmp_path / "unmasked.pth", device="cpu").features(tiny_io["input"])
    assert (unmasked - _expected_grid(tiny_io)).abs().max() > 0.1


def _edit_original(reference, tmp_path, fn):
    sd = torch.load(reference / "backbones" / "dinov3_tiny_original.pth", weights_only=True)
    fn(sd)
    torch.save(sd, tmp_path / "edited.pth")
    return tmp_path / "edited.pth"


@pytest.mark.parametrize("edit,message", [
    (lambda sd: sd.pop("blocks.1.mlp.fc2.bias"), "missing key 'blocks.1.mlp.fc2.bias'"),
    (lambda sd: sd.pop("norm.weight"), "missing key 'norm.weight'"),
    (lambda sd: sd.update({"blocks.0.attn.extra": torch.zeros(3)}), "unexpected key 'blocks.0.attn.extra'"),
    (lambda sd: sd.update({"head.weight": torch.zeros(3)}), "unexpected key 'head.weight'"),
    (lambda sd: sd.update({"blocks.0.ls1.gamma": torch.zeros(65)}), r"key 'blocks.0.ls1.gamma' has shape \(65,\)"),
])
def test_original_checkpoint_is_loaded_strictly(reference, tmp_path, edit, message):
    with pytest.raises(MocaError, match=message):
        load_backbone(_edit_original(reference, tmp_path, edit), device="cpu")


def _hf_copy(reference, tmp_path, edit=None):
    d = tmp_path / "hf"
    shutil.copytree(reference / "backbones" / "dinov3_tiny_hf", d)
    d.chmod(0o755)
    for p in d.iterdir():
        p.chmod(0o644)
    if edit is not None:
        tensors = load_file(d / "model.safetensors")
        edit(tensors)
        save_file(tensors, d / "model.safetensors", metadata={"format": "pt"})
    return d


@pytest.mark.parametrize("edit,message", [
    (lambda t: t.pop("layer.1.attention.q_proj.bias"), "missing key 'layer.1.attention.q_proj.bias'"),
    (lambda t: t.update({"layer.0.attention.k_proj.bias": torch.zeros(64)}),
     "unexpected key 'layer.0.attention.k_proj.bias'"),
])
def test_hf_directory_is_loaded_strictly(reference, tmp_path, edit, message):
    with pytest.raises(MocaError, match=message):
        load_backbone(_hf_copy(reference, tmp_path, edit), device="cpu")


def test_bad_paths_are_user_errors(reference, tmp_path):
    with pytest.raises(MocaError, match="not found"):
        load_backbone(tmp_path / "nope.pth", device="cpu")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(MocaError, match="cannot be read as a PyTorch checkpoint"):
        load_backbone(tmp_path / "junk.pth", device="cpu")
    d = _hf_copy(reference, tmp_path)
    config = json.loads((d / "config.json").read_text())
    (d / "config.json").write_text(json.dumps({**config, "model_type": "vit"}))
    with pytest.raises(MocaError, match="model_type"):
        load_backbone(d, device="cpu")
    (d / "config.json").unlink()
    with pytest.raises(MocaError, match="no config.json"):
        load_backbone(d, device="cpu")
