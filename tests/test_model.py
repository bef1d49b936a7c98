"""The MoCA3D network against the reference's fixtures, and checkpoint loading/saving."""

import importlib.util
import json

import pytest
import torch
from recipes import model_config
from safetensors.torch import load_file, save_file

from moca3d_cli.config.model import MoCA3DConfig
from moca3d_cli.errors import MocaError
from moca3d_cli.model import build_model, load_model, read_metadata, save_checkpoint

# The reference's output names -> ours; tolerances from reference/README.md (CPU float32).
REFERENCE_OUTPUTS = {
    "heatmaps": ("output.corner heatmaps", 1e-4),
    "depth_maps": ("output.corner depths", 1e-4),
    "corners_px": ("output.corner coords", 1e-2),
    "depths_virtual": ("output.sampled depths", 1e-4),
}

SMALL = dict(feature_channels=64, d_model=64, nhead=4, encoder_layers=1, decoder_layers=1, dim_feedforward=96)


def reference_weights(reference, seed: int) -> dict:
    spec = importlib.util.spec_from_file_location("make_weights", reference / "make_weights.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.build_state_dict(reference / "official_state_dict.json", seed)


def assert_matches_reference_forward(model, fixture_file) -> None:
    """Eval-mode outputs of `model` on the fixture's inputs vs the reference's outputs (any batch)."""
    fx = load_file(str(fixture_file))
    with torch.no_grad():
        out = model(fx["input.f_dino"].float(), fx["input.bbx2d_tight"], fx["input.padding_mask"],
                    return_decoder_feat=True)
    for ours, (theirs, atol) in REFERENCE_OUTPUTS.items():
        err = (out[ours] - fx[theirs]).abs().max().item()
        assert err <= atol, f"{ours}: max |Δ| {err:.3g} > {atol}"
    sub4 = out["decoder_feat"][:, :, ::4, ::4]
    assert (sub4 - fx["output.decoder_feat_sub4"]).abs().max().item() <= 1e-4


@pytest.fixture(scope="module")
def weights_seed0(reference):
    return reference_weights(reference, 0)


@pytest.mark.parametrize("weights_seed", [0])
def test_forward_matches_reference(reference, tmp_path, weights_seed, weights_seed0):
    # Loaded the way the released checkpoint is: a safetensors file without our metadata.
    path = tmp_path / "moca3d.safetensors"
    save_file(weights_seed0 if weights_seed == 0 else reference_weights(reference, weights_seed), str(path))
    model = load_model(path)
    assert not model.training
    assert_matches_reference_forward(model, reference / f"official_forward_seed{weights_seed}.safetensors")


def test_default_config_has_reference_state_dict(reference, tmp_path):
    manifest = json.loads((reference / "official_state_dict.json").read_text())
    model = build_model()
    assert sum(p.numel() for p in model.parameters()) == manifest["total_parameters"] == 19_038_577
    path = save_checkpoint(tmp_path / "ours.safetensors", model, model.config, {"epoch": 3})
    saved = load_file(str(path))  # what the reference's loader sees
    assert sorted(saved) == sorted(e["name"] for e in manifest["state_dict"])
    for e in manifest["state_dict"]:
        assert list(saved[e["name"]].shape) == e["shape"]
        assert str(saved[e["name"]].dtype) == f"torch.{e['dtype']}"
    assert [k for k in model.state_dict()] == [e["name"] for e in manifest["state_dict"]]
    assert read_metadata(path)["epoch"] == "3"


def test_torch_saved_reference_state_dict_loads(tmp_path, weights_seed0):
    weights = weights_seed0
    pth = tmp_path / "best_uv.pth"
    torch.save({f"module.{k}": v for k, v in weights.items()}, pth)  # a DDP-prefixed one, as loaders strip
    model = load_model(pth)
    for k, v in model.state_dict().items():
        assert torch.equal(v, weights[k]), k


def test_our_checkpoint_roundtrip_keeps_config(tmp_path):
    cfg = model_config(**SMALL, use_box_prior=False, soft_argmax_mask_padding=True, heatmap_size=64)
    model = build_model(cfg)
    path = save_checkpoint(tmp_path / "ckpt" / "last.safetensors", model, cfg)
    loaded = load_model(path)
    assert loaded.config == cfg
    assert not loaded.training
    x, box, mask = _inputs(cfg, batch=2)
    model.eval()
    with torch.no_grad():
        a, b = model(x, box, mask), loaded(x, box, mask)
    assert a["heatmaps"].shape == (2, 8, 64, 64)
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_sizes_inferred_from_shapes_without_metadata(tmp_path):
    cfg = model_config(**SMALL)
    model = build_model(cfg).eval()
    pth = tmp_path / "plain.pth"
    torch.save(model.state_dict(), pth)
    loaded = load_model(pth, nhead=4)
    for key in ("feature_channels", "d_model", "encoder_layers", "decoder_layers", "dim_feedforward", "heatmap_size"):
        assert getattr(loaded.config, key) == getattr(cfg, key), key
    with pytest.raises(MocaError, match="pass model.nhead=N"):
        load_model(pth)  # the file cannot say its head count, and it is not the released network
    direct = model_config(**SMALL, head="direct", direct_roi_size=5, direct_compress_channels=16, direct_hidden=32)
    torch.save(build_model(direct).state_dict(), pth)
    inferred = load_model(pth, nhead=4).config
    assert (inferred.head, inferred.direct_roi_size, inferred.direct_compress_channels, inferred.direct_hidden) == \
        ("direct", 5, 16, 32)


def test_strict_keys_and_shapes_are_errors(tmp_path):
    cfg = model_config(**SMALL)
    state = build_model(cfg).state_dict()
    missing = {k: v for k, v in state.items() if k != "box_embedding.id_embed.weight"}
    with pytest.raises(MocaError, match="missing key 'box_embedding.id_embed.weight'"):
        load_model(missing, nhead=4)
    with pytest.raises(MocaError, match="unexpected key 'extra.weight'"):
        load_model({**state, "extra.weight": torch.zeros(1)}, nhead=4)
    with pytest.raises(MocaError, match="has shape"):
        load_model(state, nhead=4, dim_feedforward=128)
    with pytest.raises(MocaError, match="unknown key 'no_such_option'"):
        load_model(state, nhead=4, no_such_option=1)
    with pytest.raises(MocaError, match="not found"):
        load_model(tmp_path / "absent.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a checkpoint at all")
    with pytest.raises(MocaError, match="junk.safetensors"):
        load_model(tmp_path / "junk.safetensors")


def test_save_is_atomic(tmp_path, monkeypatch):
    import safetensors.torch

    cfg = model_config(**SMALL)
    model = build_model(cfg)
    path = save_checkpoint(tmp_path / "last.safetensors", model, cfg)
    before = path.read_bytes()

    def broken(tensors, filename, metadata=None):
        open(filename, "wb").write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(safetensors.torch, "save_file", broken)
    with pytest.raises(OSError):
        save_checkpoint(path, model, cfg)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.safetensors"]


def _inputs(cfg: MoCA3DConfig, batch: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    grid = cfg.feature_grid
    x = torch.randn(batch, cfg.feature_channels, grid, grid, generator=g)
    xy = torch.rand(batch, 2, generator=g) * 0.5
    box = torch.cat([xy, xy + 0.2 + 0.2 * torch.rand(batch, 2, generator=g)], dim=1)
    mask = torch.zeros(batch, cfg.input_size, cfg.input_size, dtype=torch.bool)
    mask[0, :100] = True
    mask[0, -90:] = True
    return x, box, mask


def test_forward_shapes_and_units():
    cfg = model_config(**SMALL)
    model = build_model(cfg).eval()
    x, box, mask = _inputs(cfg, batch=3)
    with torch.no_grad():
        out = model(x, box, mask, return_decoder_feat=True)
    assert out["heatmaps"].shape == out["depth_maps"].shape == (3, 8, 128, 128)
    assert out["corners_px"].shape == (3, 8, 2)
    assert out["depths_virtual"].shape == (3, 8)
    assert out["decoder_feat"].shape == (3, 64, 32, 32)
    assert (out["heatmaps"][0, :, :25] == 0).all()  # padding rows (100 px = 25 heatmap rows)
    assert (out["corners_px"] >= 0).all()
    assert (out["corners_px"] <= 4 * 127).all()
    with torch.no_grad():
        assert torch.allclose(model(x.half(), box, mask)["heatmaps"], model(x.half().float(), box, mask)["heatmaps"])
    with pytest.raises(MocaError, match=r"features have shape \(3, 32, 32, 32\)"):
        model(x[:, :32], box, mask)


@pytest.mark.parametrize("head", ["heatmap", "direct"])
def test_image_context_once_per_image_equals_forward_per_box(head):
    # Predictor.heads computes the box-independent part once per image and gathers it per box (`owner`).
    cfg = model_config(**SMALL, head=head)
    model = build_model(cfg).eval()
    x, _, mask = _inputs(cfg, batch=3)
    mask[2, :, -200:] = True
    owner = torch.tensor([0, 0, 1, 2, 2, 2])
    xy = torch.rand(len(owner), 2, generator=torch.Generator().manual_seed(1)) * 0.5
    box = torch.cat([xy, xy + 0.4], dim=1)
    with torch.inference_mode():
        per_box = model(x[owner], box, mask[owner])
        context = model.image_context(x, mask)
        shared = model.boxes(context, box, owner)
        sparse = model.boxes(context, box, owner, depth_maps=False)     # the depth head only at the corners
    assert per_box.keys() == shared.keys()
    for key, value in per_box.items():
        torch.testing.assert_close(shared[key], value, rtol=1e-5, atol=1e-5, msg=key)
    assert sparse.keys() == per_box.keys() - ({"depth_maps"} if head == "heatmap" else set())
    for key, value in sparse.items():
        torch.testing.assert_close(value, per_box[key], rtol=1e-5, atol=1e-5, msg=key)


def test_init_gate_and_heatmap_bias():
    model = build_model(model_config(**SMALL))
    assert model.box_prior_alpha_logit.item() == -3.0
    assert model.box_prior_alpha_logit.shape == ()
    heads = model.prediction_heads.heads_dict
    assert torch.all(heads["corner heatmaps"][2].bias == -2.19)
    for t in (heads["corner heatmaps"][0].bias, heads["corner depths"][0].bias, heads["corner depths"][2].bias):
        assert torch.all(t == 0)
    layers = build_model(model_config(**{**SMALL, "encoder_layers": 2})).transformer_encoder.layers
    assert torch.equal(layers[0].linear1.weight, layers[1].linear1.weight)  # deep copies of one layer (DETR)


def test_model_info_command(tmp_path, capsys):
    from moca3d_cli.cli import main

    assert main(["model-info"]) == 0
    out = capsys.readouterr().out
    assert "19,038,577" in out
    assert "transformer_decoder" in out
    assert "upsample.up2" in out
    cfg = model_config(**SMALL)
    path = save_checkpoint(tmp_path / "small.safetensors", build_model(cfg), cfg)
    assert main(["model-info", str(path)]) == 0
    total = sum(p.numel() for p in build_model(cfg).parameters())
    assert f"{total:,}" in capsys.readouterr().out
    assert main(["model-info", "--recipe", "demo", "model.head=direct"]) == 0
    assert "direct_head" in capsys.readouterr().out
    assert main(["model-info", str(path), "--recipe", "demo"]) == 1
    assert main(["model-info", "model.nhead=5"]) == 1
    assert "not divisible by nhead 5" in capsys.readouterr().err
