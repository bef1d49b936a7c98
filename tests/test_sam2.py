"""SAM2 loading (original .pt and Hugging Face folder) against the original predictor's outputs,
the architecture read from an original checkpoint's shapes (every released Hiera size), batched box
prompts, the mask -> tight box rule, and the errors a user can cause."""

import dataclasses
import shutil

import cv2
import numpy as np
import pytest
import torch
import yaml
from oracles import sam2_hf_folder
from safetensors.torch import load_file, save_file

from moca3d_cli.boxfill import sam2 as sam2_module
from moca3d_cli.boxfill.boxes import Sam2BoxFiller, mask_boxes
from moca3d_cli.boxfill.sam2 import Sam2Predictor, load_sam2, preprocess
from moca3d_cli.boxfill.sam2_checkpoint import (
    RELEASED_SIZES,
    Sam2Arch,
    infer_architecture,
    original_state_dict_from_hf,
)
from moca3d_cli.errors import MocaError

ATOL = 1e-5


@pytest.fixture(scope="module")
def fixtures(reference):
    d = reference / "backbones"
    image = cv2.cvtColor(cv2.imread(str(d / "sam2_input.png")), cv2.COLOR_BGR2RGB)
    return {"dir": d, "image": image, "io": load_file(str(d / "sam2_tiny_io.safetensors"))}


@pytest.fixture(scope="module")
def tiny_pt(fixtures, tmp_path_factory):
    """The fixture checkpoint and its config, copied so that sha256 sidecars stay out of the reference."""
    d = tmp_path_factory.mktemp("sam2")
    for name in ("sam2_tiny_original.pt", "sam2_tiny_original.yaml"):
        shutil.copy(fixtures["dir"] / name, d / name)
    return d / "sam2_tiny_original.pt"


@pytest.fixture(scope="module")
def original(tiny_pt):
    return load_sam2(tiny_pt, device="cpu")


@pytest.fixture(scope="module")
def hf_dir(tiny_pt, tmp_path_factory):
    return sam2_hf_folder(tiny_pt, tmp_path_factory.mktemp("sam2_hf") / "tiny")


@pytest.fixture(scope="module")
def hf(hf_dir):
    return load_sam2(hf_dir, device="cpu")


@pytest.fixture(scope="module")
def encoded(original, fixtures):
    return original.set_image(fixtures["image"])


@pytest.fixture(scope="module")
def encoded_hf(hf, fixtures):
    return hf.set_image(fixtures["image"])


def _check_reference(predictor, image, io):
    feats = predictor.set_image(image)
    torch.testing.assert_close(feats.image_embed, io["image_embed"], atol=ATOL, rtol=0)
    torch.testing.assert_close(feats.high_res_feats[0], io["high_res_feat0"], atol=ATOL, rtol=0)
    torch.testing.assert_close(feats.high_res_feats[1], io["high_res_feat1"], atol=ATOL, rtol=0)
    out = predictor.predict_boxes(feats, io["box"].numpy()[None])
    torch.testing.assert_close(out.low_res_masks, io["low_res_masks"], atol=ATOL, rtol=0)
    torch.testing.assert_close(out.iou_predictions, io["iou_predictions"], atol=ATOL, rtol=0)
    assert torch.equal(out.masks, io["masks"])


def test_preprocess_matches_predictor_transforms(fixtures):
    torch.testing.assert_close(preprocess(fixtures["image"]), fixtures["io"]["input"], atol=1e-6, rtol=0)


def test_original_pt_reproduces_reference(original, fixtures):
    assert original.dynamic_multimask  # the composed fixture config enables the stability fallback
    _check_reference(original, fixtures["image"], fixtures["io"])


def test_stability_fallback_off_gives_token0_output(tiny_pt, fixtures, encoded):
    io = fixtures["io"]
    p = load_sam2(tiny_pt, device="cpu", dynamic_multimask=False)
    assert not p.dynamic_multimask
    out = p.predict_boxes(encoded, io["box"].numpy()[None])  # same weights: the encoder output is shared
    torch.testing.assert_close(out.low_res_masks, io["nodynamic_low_res_masks"], atol=ATOL, rtol=0)
    torch.testing.assert_close(out.iou_predictions, io["nodynamic_iou_predictions"], atol=ATOL, rtol=0)


def test_hf_folder_reproduces_reference(hf_dir, hf, fixtures):
    assert (hf_dir / "config.json").is_file() and (hf_dir / "model.safetensors").is_file()
    assert isinstance(hf, Sam2Predictor) and hf.dynamic_multimask  # carried over from the original config
    _check_reference(hf, fixtures["image"], fixtures["io"])


@pytest.mark.parametrize("fmt", ["original", "hf"])
def test_batch_equals_one_by_one(fmt, original, encoded, hf, encoded_hf, monkeypatch):
    predictor, feats = (original, encoded) if fmt == "original" else (hf, encoded_hf)
    boxes = np.array([[170, 120, 460, 370], [10, 20, 200, 150], [300.5, 200.25, 639, 479], [0, 0, 80, 60]],
                     dtype=np.float32)
    batch = predictor.predict_boxes(feats, boxes)
    assert batch.masks.shape == (4, 480, 640) and batch.low_res_masks.shape == (4, 256, 256)
    monkeypatch.setattr(sam2_module, "DECODE_BATCH", 3)  # a batch of 3, then a batch of 1
    split = predictor.predict_boxes(feats, boxes)
    torch.testing.assert_close(split.low_res_masks, batch.low_res_masks, atol=ATOL, rtol=0)
    for i, box in enumerate(boxes):
        one = predictor.predict_boxes(feats, box[None])
        torch.testing.assert_close(batch.low_res_masks[i], one.low_res_masks[0], atol=ATOL, rtol=0)
        torch.testing.assert_close(batch.iou_predictions[i], one.iou_predictions[0], atol=ATOL, rtol=0)
        assert torch.equal(batch.masks[i], one.masks[0])


def test_mask_box_rule():
    masks = np.zeros((4, 10, 12), dtype=bool)
    masks[1, 4, 7] = True                 # a single pixel: width and height 0 -> rejected
    masks[2, 2:6, 3:9] = True             # rows 2..5, cols 3..8
    masks[2, 7, 10] = True                # a stray pixel widens the extent
    masks[3, 3:5, 5] = True               # one column wide -> rejected
    boxes, ok = mask_boxes(masks)
    assert ok.tolist() == [False, False, True, False]
    np.testing.assert_array_equal(boxes[2], [3, 2, 10, 7])
    assert boxes.dtype == np.float64 and np.isnan(boxes[~ok]).all()
    boxes_cont, ok_cont = mask_boxes(masks, inclusive_end=False)
    np.testing.assert_array_equal(boxes_cont[2], [3, 2, 11, 8])
    assert ok_cont.tolist() == ok.tolist()


def test_box_filler(tiny_pt, fixtures, original, encoded):
    filler = Sam2BoxFiller(tiny_pt, device="cpu")
    assert len(filler.checkpoint_sha256) == 64
    io = fixtures["io"]
    prompts = np.array([io["box"].numpy(), [10, 20, 200, 150]], dtype=np.float64)
    boxes, ok = filler.boxes(fixtures["image"], prompts)
    expected, expected_ok = mask_boxes(original.predict_boxes(encoded, prompts).masks.numpy())
    assert ok.tolist() == expected_ok.tolist() and ok[0]
    np.testing.assert_array_equal(boxes, expected)
    # the reference mask's extent, from the stored full-size mask
    ys, xs = np.nonzero(io["masks"][0].numpy())
    np.testing.assert_array_equal(boxes[0], [xs.min(), ys.min(), xs.max(), ys.max()])
    empty_boxes, empty_ok = filler.boxes(fixtures["image"], np.zeros((0, 4)))
    assert empty_boxes.shape == (0, 4) and empty_ok.shape == (0,)


def _one_line_naming(exc, name):
    msg = str(exc.value)
    assert "\n" not in msg and name in msg, msg
    return msg


def test_missing_and_corrupt_checkpoints(tmp_path):
    with pytest.raises(MocaError) as e:
        load_sam2(tmp_path / "sam2.1_hiera_large.pt", device="cpu")
    _one_line_naming(e, "sam2.1_hiera_large.pt")
    bad = tmp_path / "sam2.1_hiera_tiny.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(MocaError) as e:
        load_sam2(bad, device="cpu")
    _one_line_naming(e, str(bad))
    wrong = tmp_path / "sam2.1_hiera_small.pt"
    torch.save({"model": {"x": 1}}, wrong)
    with pytest.raises(MocaError) as e:
        load_sam2(wrong, device="cpu")
    _one_line_naming(e, str(wrong))


def test_config_cannot_be_inferred(tmp_path, tiny_pt):
    ckpt = tmp_path / "my_sam.pt"
    shutil.copy(tiny_pt, ckpt)
    with pytest.raises(MocaError) as e:
        load_sam2(ckpt, device="cpu")
    _one_line_naming(e, str(ckpt))


def test_official_name_does_not_pick_the_architecture(tmp_path, tiny_pt):
    # the tiny fixture's weights under a released name, without their config: the shapes decide, and
    # they are no released size, so the heads and global-attention blocks cannot be known
    ckpt = tmp_path / "sam2.1_hiera_tiny.pt"
    shutil.copy(tiny_pt, ckpt)
    with pytest.raises(MocaError) as e:
        load_sam2(ckpt, device="cpu")
    msg = _one_line_naming(e, str(ckpt))
    assert "[1, 1, 2, 1]" in msg and "[16, 32, 64, 128]" in msg and "sam2.1_hiera_tiny.yaml" in msg


def _load_edited(tmp_path, tiny_pt, sd: dict, key: str):
    """Save an edited original state dict beside the fixture's config; loading it must fail in one line
    naming `key`. -> (the checkpoint, the message)."""
    ckpt = tmp_path / "sam2_tiny_original.pt"
    torch.save({"model": sd}, ckpt)
    shutil.copy(tiny_pt.with_suffix(".yaml"), tmp_path / "sam2_tiny_original.yaml")
    with pytest.raises(MocaError) as e:
        load_sam2(ckpt, device="cpu")
    return ckpt, _one_line_naming(e, key)


@pytest.mark.parametrize("change", ["extra", "missing"])
def test_state_dict_key_errors(tmp_path, tiny_pt, change):
    sd = torch.load(tiny_pt, map_location="cpu", weights_only=True)["model"]
    if change == "extra":
        sd["image_encoder.trunk.surplus_weight"] = torch.zeros(3)
        key = "image_encoder.trunk.surplus_weight"
    else:
        key = "sam_mask_decoder.iou_token.weight"
        del sd[key]
    ckpt, msg = _load_edited(tmp_path, tiny_pt, sd, key)
    assert str(ckpt) in msg and ("unexpected" if change == "extra" else "missing") in msg


def test_hf_folder_errors(tmp_path, hf_dir):
    broken = tmp_path / "hf"
    shutil.copytree(hf_dir, broken)
    (broken / "model.safetensors").unlink()
    with pytest.raises(MocaError) as e:
        load_sam2(broken, device="cpu")
    _one_line_naming(e, "model.safetensors")
    (broken / "model.safetensors").write_bytes(b"\x00" * 64)
    with pytest.raises(MocaError) as e:
        load_sam2(broken, device="cpu")
    _one_line_naming(e, str(broken))


@pytest.mark.parametrize("change", ["missing", "shape"])
def test_hf_folder_key_errors(tmp_path, hf_dir, change):
    folder = tmp_path / "hf"
    shutil.copytree(hf_dir, folder)
    sd = load_file(str(folder / "model.safetensors"))
    key = "mask_decoder.iou_token.weight"
    if change == "missing":
        del sd[key]
    else:
        sd[key] = torch.zeros(1, 5)
    save_file(sd, str(folder / "model.safetensors"), metadata={"format": "pt"})
    with pytest.raises(MocaError) as e:
        load_sam2(folder, device="cpu")
    msg = _one_line_naming(e, key)
    assert "model.safetensors" in msg and ("missing" if change == "missing" else "wrong shapes") in msg


@pytest.mark.parametrize("change", ["missing", "shape"])
def test_state_dict_shape_and_part_errors(tmp_path, tiny_pt, change):
    sd = torch.load(tiny_pt, map_location="cpu", weights_only=True)["model"]
    key = "sam_mask_decoder.iou_token.weight" if change == "shape" else "image_encoder.trunk.pos_embed_window"
    if change == "shape":
        sd[key] = torch.zeros(1, 5)
    else:
        del sd[key]  # a shape the architecture is read from
    ckpt, msg = _load_edited(tmp_path, tiny_pt, sd, key)
    assert str(ckpt) in msg and ("(1, 5)" in msg if change == "shape" else "missing" in msg)


# ---------------------------------------------------------------------------------------------
# architecture from the shapes, for every released Hiera size

# The packaged sam2.1_hiera_{t,s,b+,l}.yaml (and sam2's Hiera defaults for what b+ leaves out):
# blocks per stage, embed dim, heads, global-attention blocks, window sizes, positional-embedding background
PACKAGED = {"tiny": ([1, 2, 7, 2], 96, 1, [5, 7, 9], [8, 4, 14, 7], [7, 7]),
            "small": ([1, 2, 11, 2], 96, 1, [7, 10, 13], [8, 4, 14, 7], [7, 7]),
            "base_plus": ([2, 3, 16, 3], 112, 2, [12, 16, 20], [8, 4, 14, 7], [14, 14]),
            "large": ([2, 6, 36, 4], 144, 2, [23, 33, 43], [8, 4, 16, 8], [7, 7])}


def _original_layout(arch: Sam2Arch, device="cpu", seed=0):
    """A random transformers Sam2Model of `arch` and its weights in the original SAM2 key layout."""
    from transformers import Sam2Model

    torch.manual_seed(seed)
    with torch.device(device):
        model = Sam2Model(arch.hf_config()).eval()
    # the HF model holds the prompt encoder's Fourier matrix twice; the original once
    with torch.no_grad():
        model.shared_image_embedding.positional_embedding.copy_(
            model.prompt_encoder.shared_embedding.positional_embedding)
    return model, original_state_dict_from_hf(model.state_dict())


def _config_yaml(arch: Sam2Arch) -> dict:
    """`arch` written as an original SAM2 config (the fields our loader reads; `_target_`s as sam2 writes them)."""
    return {"model": {
        "_target_": "sam2.modeling.sam2_base.SAM2Base", "image_size": arch.image_size,
        "image_encoder": {"_target_": "sam2.modeling.backbones.image_encoder.ImageEncoder", "scalp": 1,
                          "trunk": {"_target_": "sam2.modeling.backbones.hieradet.Hiera",
                                    "embed_dim": arch.stage_dims[0], "num_heads": arch.stage_heads[0],
                                    "stages": list(arch.blocks_per_stage),
                                    "global_att_blocks": list(arch.global_att_blocks),
                                    "window_spec": list(arch.window_spec),
                                    "window_pos_embed_bkg_spatial_size": list(arch.window_pos_embed_bkg)},
                          "neck": {"_target_": "sam2.modeling.backbones.image_encoder.FpnNeck",
                                   "d_model": arch.d_model, "backbone_channel_list": list(arch.backbone_channel_list),
                                   "fpn_top_down_levels": list(arch.fpn_top_down_levels)}},
        "use_high_res_features_in_sam": True, "directly_add_no_mem_embed": True,
        "sam_mask_decoder_extra_args": {"dynamic_multimask_via_stability": arch.dynamic_multimask}}}


@pytest.mark.parametrize("size", list(PACKAGED))
def test_released_sizes_inferred_from_shapes(size, tmp_path):
    """Full-size layouts (shapes only, on the meta device): the shapes alone give back the architecture."""
    _, sd = _original_layout(RELEASED_SIZES[size], device="meta")
    arch = infer_architecture(sd, tmp_path / "any_name.pt")
    backbone = arch.hf_config().vision_config.backbone_config
    stages, embed, heads, global_att, windows, bkg = PACKAGED[size]
    assert backbone.blocks_per_stage == stages and backbone.embed_dim_per_stage == [embed * 2 ** i for i in range(4)]
    assert backbone.num_attention_heads_per_stage == [heads * 2 ** i for i in range(4)]
    assert backbone.global_attention_blocks == global_att and backbone.window_size_per_stage == windows
    assert backbone.window_positional_embedding_background_size == bkg
    assert arch.hf_config().vision_config.backbone_channel_list == [embed * 2 ** i for i in range(4)][::-1]
    assert arch.d_model == 256
    # the reference's box fill builds the packaged configs with apply_postprocessing=False: no stability fallback
    assert not arch.hf_config().mask_decoder_config.dynamic_multimask_via_stability


@pytest.mark.parametrize("size", list(PACKAGED))
def test_each_hiera_layout_loads_from_original_keys(size, tmp_path, one_thread):
    """Each released depth/stage layout at a tiny width: written in the original key layout with its config
    beside it, loaded back strictly, it is the same architecture and gives the same masks."""
    arch = dataclasses.replace(RELEASED_SIZES[size], stage_dims=(8, 16, 32, 64), backbone_channel_list=(64, 32, 16, 8),
                               d_model=32, image_size=256, dynamic_multimask=True)
    model, sd = _original_layout(arch)
    ckpt = tmp_path / "custom.pt"
    torch.save({"model": sd}, ckpt)
    (tmp_path / "custom.yaml").write_text(yaml.safe_dump(_config_yaml(arch)))
    assert infer_architecture(sd, ckpt) == arch
    loaded = load_sam2(ckpt, device="cpu")
    assert loaded.image_size == 256 and loaded.dynamic_multimask
    image = np.random.default_rng(1).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    boxes = np.array([[20, 10, 120, 100], [0, 0, 60, 50]], dtype=np.float32)
    want = Sam2Predictor(model, torch.device("cpu"))(image, boxes)
    got = loaded(image, boxes)
    torch.testing.assert_close(got.low_res_masks, want.low_res_masks, atol=0, rtol=0)
    torch.testing.assert_close(got.iou_predictions, want.iou_predictions, atol=0, rtol=0)
    assert torch.equal(got.masks, want.masks)
    # without the config the heads/global blocks are unknowable: one line, not a guess
    (tmp_path / "custom.yaml").unlink()
    with pytest.raises(MocaError) as e:
        load_sam2(ckpt, device="cpu")
    _one_line_naming(e, "custom.yaml")


def test_config_that_contradicts_the_weights(tmp_path, tiny_pt):
    cfg = yaml.safe_load(tiny_pt.with_suffix(".yaml").read_text())
    cfg["model"]["image_encoder"]["trunk"]["stages"] = [1, 2, 7, 2]
    ckpt = tmp_path / "sam2_tiny_original.pt"
    shutil.copy(tiny_pt, ckpt)
    (tmp_path / "sam2_tiny_original.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(MocaError) as e:
        load_sam2(ckpt, device="cpu")
    msg = _one_line_naming(e, "trunk.stages")
    assert "[1, 2, 7, 2]" in msg.replace("(", "[").replace(")", "]") and str(ckpt) in msg
    cfg["model"]["image_encoder"]["trunk"]["stages"] = "${oops}"  # an unresolved interpolation
    (tmp_path / "sam2_tiny_original.yaml").write_text(yaml.safe_dump(cfg))
    with pytest.raises(MocaError) as e:
        load_sam2(ckpt, device="cpu")
    _one_line_naming(e, "model.image_encoder.trunk.stages")


def test_config_targets_are_never_instantiated(tmp_path, tiny_pt, fixtures):
    """A YAML beside a checkpoint is read as data: a `_target_` that would write a file never runs."""
    marker = tmp_path / "marker"
    ckpt = tmp_path / "sam2_tiny_original.pt"
    shutil.copy(tiny_pt, ckpt)
    # a config that is only a call: one line naming the file
    (tmp_path / "sam2_tiny_original.yaml").write_text(yaml.safe_dump(
        {"_target_": "shutil.copyfile", "src": str(ckpt), "dst": str(marker)}))
    with pytest.raises(MocaError) as e:
        load_sam2(ckpt, device="cpu")
    _one_line_naming(e, "sam2_tiny_original.yaml")
    assert not marker.exists()
    # the real config with every `_target_` turned into that call: loads, the calls ignored
    cfg = yaml.safe_load(tiny_pt.with_suffix(".yaml").read_text())

    def poison(node):
        if isinstance(node, dict):
            if "_target_" in node:
                node.update({"_target_": "shutil.copyfile", "src": str(ckpt), "dst": str(marker)})
            for v in node.values():
                poison(v)

    poison(cfg)
    (tmp_path / "sam2_tiny_original.yaml").write_text(yaml.safe_dump(cfg))
    _check_reference(load_sam2(ckpt, device="cpu"), fixtures["image"], fixtures["io"])
    assert not marker.exists()


@pytest.mark.slow
def test_hiera_large_from_original_keys(tmp_path):
    """The real Hiera-L architecture (random weights) under its official name and layout, no config beside it."""
    model, sd = _original_layout(RELEASED_SIZES["large"])
    ckpt = tmp_path / "sam2.1_hiera_large.pt"
    torch.save({"model": sd}, ckpt)
    loaded = load_sam2(ckpt, device="cpu")
    assert not loaded.dynamic_multimask
    image = np.random.default_rng(0).integers(0, 256, (300, 400, 3), dtype=np.uint8)
    boxes = np.array([[50, 40, 300, 250], [10, 10, 390, 290]], dtype=np.float32)
    want, got = Sam2Predictor(model, torch.device("cpu"))(image, boxes), loaded(image, boxes)
    torch.testing.assert_close(got.low_res_masks, want.low_res_masks, atol=0, rtol=0)
    torch.testing.assert_close(got.iou_predictions, want.iou_predictions, atol=0, rtol=0)
