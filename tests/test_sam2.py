"""SAM2 loading (original .pt and Hugging Face folder) against the original predictor's outputs,
batched box prompts, the mask -> tight box rule, and the errors a user can cause."""

import shutil

import cv2
import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from moca3d_cli.data.boxfill import Sam2BoxFiller, mask_boxes
from moca3d_cli.errors import MocaError
from moca3d_cli.model import sam2 as sam2_module
from moca3d_cli.model.sam2 import (
    convert_to_hf,
    hf_config_from_original,
    load_sam2,
    original_config_path,
    preprocess,
    read_original_config,
)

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
    return convert_to_hf(tiny_pt, tmp_path_factory.mktemp("sam2_hf") / "tiny")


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
    assert type(hf).__name__ == "HFSam2" and hf.dynamic_multimask  # carried over from the original config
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


def test_wrong_config_names_keys(tmp_path, tiny_pt):
    # the tiny weights against the packaged full Hiera-T config (found from the official file name)
    ckpt = tmp_path / "sam2.1_hiera_tiny.pt"
    shutil.copy(tiny_pt, ckpt)
    with pytest.raises(MocaError) as e:
        load_sam2(ckpt, device="cpu")
    msg = _one_line_naming(e, str(ckpt))
    assert "sam2.1_hiera_t.yaml" in msg


@pytest.mark.parametrize("change", ["extra", "missing"])
def test_state_dict_key_errors(tmp_path, tiny_pt, change):
    sd = torch.load(tiny_pt, map_location="cpu", weights_only=True)["model"]
    if change == "extra":
        sd["image_encoder.trunk.surplus_weight"] = torch.zeros(3)
        key = "image_encoder.trunk.surplus_weight"
    else:
        key = "sam_mask_decoder.iou_token.weight"
        del sd[key]
    ckpt = tmp_path / "sam2_tiny_original.pt"
    torch.save({"model": sd}, ckpt)
    shutil.copy(tiny_pt.with_suffix(".yaml"), tmp_path / "sam2_tiny_original.yaml")
    with pytest.raises(MocaError) as e:
        load_sam2(ckpt, device="cpu")
    msg = _one_line_naming(e, key)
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


@pytest.mark.parametrize("name, config", [
    ("sam2.1_hiera_large.pt", "sam2.1/sam2.1_hiera_l.yaml"),
    ("sam2.1_hiera_base_plus.pt", "sam2.1/sam2.1_hiera_b+.yaml"),
    ("sam2.1_hiera_s.pt", "sam2.1/sam2.1_hiera_s.yaml"), ("sam2_hiera_tiny.pt", "sam2/sam2_hiera_t.yaml")])
def test_config_from_official_name(tmp_path, name, config):
    path = original_config_path(tmp_path / name)
    assert path.as_posix().endswith("configs/" + config) and path.is_file()


def test_packaged_config_keeps_reference_fill_semantics():
    # the reference's box fill builds with apply_postprocessing=False: no stability fallback
    cfg = read_original_config(original_config_path("sam2.1_hiera_large.pt"))
    assert not hf_config_from_original(cfg).mask_decoder_config.dynamic_multimask_via_stability


def test_convert_refuses_existing_folder(tiny_pt, hf_dir):
    with pytest.raises(MocaError) as e:
        convert_to_hf(tiny_pt, hf_dir)
    _one_line_naming(e, str(hf_dir))


@pytest.mark.slow
def test_hiera_large_converted_matches_original(tmp_path):
    """The real Hiera-L architecture (random weights): original and converted HF agree."""
    from moca3d_cli.model.sam2 import HFSam2, OriginalSam2, build_original_model

    torch.manual_seed(0)
    model = build_original_model(original_config_path("sam2.1_hiera_large.pt"))
    ckpt = tmp_path / "sam2.1_hiera_large.pt"
    torch.save({"model": model.state_dict()}, ckpt)
    original_l = OriginalSam2(model, torch.device("cpu"), 1024)
    hf_l = load_sam2(convert_to_hf(ckpt, tmp_path / "hf"), device="cpu")
    assert isinstance(hf_l, HFSam2) and not hf_l.dynamic_multimask
    image = np.random.default_rng(0).integers(0, 256, (300, 400, 3), dtype=np.uint8)
    boxes = np.array([[50, 40, 300, 250], [10, 10, 390, 290]], dtype=np.float32)
    a, b = original_l.set_image(image), hf_l.set_image(image)
    torch.testing.assert_close(b.image_embed, a.image_embed, atol=1e-4, rtol=0)
    out_a, out_b = original_l.predict_boxes(a, boxes), hf_l.predict_boxes(b, boxes)
    torch.testing.assert_close(out_b.low_res_masks, out_a.low_res_masks, atol=1e-4, rtol=0)
    torch.testing.assert_close(out_b.iou_predictions, out_a.iou_predictions, atol=1e-5, rtol=0)
