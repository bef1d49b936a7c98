"""MoCA3D-Cube: rotations, geometric priors, the adapter, its loss and its checkpoints (no training data)."""

import math

import numpy as np
import pytest
import torch
from oracles import egocentric_to_allocentric, matrix_to_rotation_6d
from recipes import model_config, section
from safetensors.torch import load_file

from moca3d_cli.config.model import CubeConfig
from moca3d_cli.config.train import CubeLossConfig
from moca3d_cli.data.synth_scenes import cuboid_corners, rotation
from moca3d_cli.errors import MocaError
from moca3d_cli.geometry import box3d_iou
from moca3d_cli.geometry.rotation import (
    allocentric_to_egocentric,
    box_corners,
    box_parameters,
    ray_yaw,
    rotation_6d_to_matrix,
    yaw_matrix,
)
from moca3d_cli.model import (
    MoCA3DCube,
    build_model,
    has_cube_head,
    load_cube_model,
    load_model,
    read_metadata,
    save_checkpoint,
)
from moca3d_cli.model.cube import CubeHead, erase_rois, geometric_priors, hand_features, to_image_frame
from moca3d_cli.model.cube_loss import CubeLoss, chamfer

TINY = model_config(feature_channels=8, d_model=16, nhead=2, encoder_layers=1, decoder_layers=1, dim_feedforward=32,
                    heatmap_size=64)
TINY_CUBE = section("cube", CubeConfig, roi_channels=8, hidden=16)


def random_boxes(n, seed=0):
    """Omni3D-convention boxes (n, 8, 3) in front of a camera, any yaw, some pitch and roll."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        R = rotation(rng.uniform(-math.pi, math.pi), rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2))
        centre = [rng.uniform(-4, 4), rng.uniform(-1, 2), rng.uniform(4, 40)]
        out.append(cuboid_corners(centre, rng.uniform(0.3, 5.0, size=3), R))
    return torch.tensor(np.array(out))


def camera(n, W=1242, H=375, f=721.5):
    K = torch.tensor([[f, 0.0, W / 2 + 3.0], [0.0, f * 1.01, H / 2 - 2.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return K.expand(n, 3, 3).clone()


def project(points, K):
    p = points @ K.transpose(1, 2)
    return p[..., :2] / p[..., 2:]


def test_rotation_representations_round_trip():
    boxes = random_boxes(16)
    centre, size, R = box_parameters(boxes)
    assert torch.allclose(box_corners(centre, size, R), boxes, atol=1e-9)
    assert torch.allclose(torch.linalg.det(R), torch.ones(16, dtype=R.dtype))
    assert torch.allclose(rotation_6d_to_matrix(matrix_to_rotation_6d(R)), R, atol=1e-12)
    R_allo = egocentric_to_allocentric(R, centre)
    assert torch.allclose(allocentric_to_egocentric(R_allo, centre), R, atol=1e-12)
    # Any 6-vector gives a proper rotation.
    M = rotation_6d_to_matrix(torch.randn(32, 6, dtype=torch.float64))
    assert torch.allclose(M @ M.transpose(1, 2), torch.eye(3, dtype=M.dtype).expand(32, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(M), torch.ones(32, dtype=M.dtype))


def test_allocentric_rotation_is_relative_to_the_ray():
    # A box turned to face the camera along its ray has the identity allocentric rotation wherever it is.
    centres = torch.tensor([[0.0, 0.5, 10.0], [5.0, 0.5, 10.0], [-8.0, 1.0, 4.0]], dtype=torch.float64)
    yaw = ray_yaw(centres)
    assert torch.allclose(yaw, torch.atan2(centres[:, 0], centres[:, 2]))
    R_allo = egocentric_to_allocentric(yaw_matrix(yaw), centres)
    assert torch.allclose(R_allo, torch.eye(3, dtype=R_allo.dtype).expand(3, 3, 3), atol=1e-12)
    # R_y takes the optical axis onto the ray's horizontal direction.
    forward = yaw_matrix(yaw) @ torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    assert torch.allclose(forward[:, 0] / forward[:, 2], centres[:, 0] / centres[:, 2])


def test_priors_recover_centre_and_cube_radius_from_exact_corners():
    boxes = random_boxes(12, seed=1)
    K = camera(12)
    priors = geometric_priors(project(boxes, K), boxes[..., 2], K)
    assert torch.allclose(priors["points_m"], boxes, atol=1e-9)
    assert torch.allclose(priors["centre_prior_m"], boxes.mean(dim=1), atol=1e-9)
    # s0 is the side of the cube whose half diagonal is the corners' mean distance to the centre.
    half_diagonal = 0.5 * (boxes[:, 6] - boxes[:, 0]).norm(dim=-1)
    assert torch.allclose(priors["size_prior_m"] * math.sqrt(3) / 2, half_diagonal, atol=1e-9)
    cube = box_corners(torch.tensor([[1.0, 0.2, 12.0]], dtype=torch.float64),
                       torch.full((1, 3), 1.7, dtype=torch.float64), torch.eye(3, dtype=torch.float64)[None])
    cube_priors = geometric_priors(project(cube, camera(1)), cube[..., 2], camera(1))
    assert cube_priors["size_prior_m"].item() == pytest.approx(1.7)
    # The 24 per-corner offsets are centred; the 5 global terms are the rays' mean, z0, X0, Y0.
    feats = hand_features(priors)
    assert feats.shape == (12, 29)
    local = feats[:, :24].view(12, 8, 3)
    assert torch.allclose(local[..., :2].mean(dim=1), torch.zeros(12, 2, dtype=feats.dtype), atol=1e-12)
    assert torch.allclose(feats[:, 26], boxes[..., 2].mean(dim=1))
    assert torch.allclose(feats[:, 27:29], boxes.mean(dim=1)[:, :2], atol=1e-9)


def test_letterbox_corners_and_virtual_depth_back_project_metrically():
    # The reference back-projects 512-frame pixels with the original K and virtual depth (docs/differences.md);
    # undoing the letterbox and the virtual scale first gives the metric box.
    boxes = random_boxes(6, seed=2)
    W, H = 1242, 375
    K = camera(6, W, H)
    scale = 512 / W
    letterbox = torch.tensor([[scale, 0.0, (512 - round(H * scale)) // 2, 0.0]] * 6, dtype=torch.float64)
    virtual_per_m = torch.full((6,), H, dtype=torch.float64) / K[:, 1, 1]
    uv512 = project(boxes, K) * scale + letterbox[:, None, 1:3]
    corners_px, depths_m = to_image_frame(uv512, boxes[..., 2] * virtual_per_m[:, None], letterbox, virtual_per_m)
    priors = geometric_priors(corners_px.double(), depths_m.double(), K)
    assert torch.allclose(priors["centre_prior_m"], boxes.mean(dim=1), rtol=1e-5)
    naive = geometric_priors(uv512, boxes[..., 2] * virtual_per_m[:, None], K)
    assert not torch.allclose(naive["centre_prior_m"], boxes.mean(dim=1), rtol=0.1)


def test_adapter_at_zero_residual_is_the_prior_box():
    torch.manual_seed(0)
    head = CubeHead(TINY_CUBE, 16, 512, 16).eval()
    with torch.no_grad():
        head.mlp[-1].weight.zero_()
    boxes = random_boxes(4, seed=3).float()
    K = camera(4).float()
    out = head(project(boxes, K), boxes[..., 2], K, torch.randn(4, 16, 32, 32),
               torch.tensor([[0.2, 0.3, 0.5, 0.6]]).expand(4, 4))
    assert torch.allclose(out["cube_centre_m"], boxes.mean(dim=1), atol=1e-4)
    assert torch.allclose(out["cube_size_m"], out["cube_size_prior_m"][:, None].expand(4, 3))
    assert torch.allclose(out["cube_rotation_allo"], torch.eye(3).expand(4, 3, 3), atol=1e-6)
    assert torch.allclose(out["cube_rotation"], yaw_matrix(ray_yaw(out["cube_centre_m"])), atol=1e-6)
    assert torch.allclose(out["cube_corners_m"], box_corners(out["cube_centre_m"], out["cube_size_m"],
                                                             out["cube_rotation"]))
    assert (out["cube_uncertainty"] > 1e-3).all()


def test_roi_erasing_zeroes_one_rectangle_and_keeps_the_mean_scale():
    torch.manual_seed(1)
    roi = torch.ones(200, 3, 7, 7)
    erased = erase_rois(roi, 0.3, 0.15, 0.45)
    hit = (erased == 0).any(dim=(1, 2, 3))
    assert 0.15 < hit.float().mean() < 0.45
    assert torch.equal(erased[~hit], roi[~hit])
    for r in erased[hit][:, 0]:
        zero = (r == 0).nonzero()
        rows, cols = zero[:, 0].unique(), zero[:, 1].unique()
        assert len(zero) == len(rows) * len(cols)                    # one rectangle
        assert 1 <= len(rows) <= 4 and 1 <= len(cols) <= 4           # 15-45 % of 7 cells, rounded
        assert r.sum().item() == pytest.approx(49.0, rel=1e-5)       # the rest rescaled


def _outputs_for(centre, size, R_allo):
    R = allocentric_to_egocentric(R_allo, centre)
    return {"cube_centre_m": centre, "cube_size_m": size, "cube_rotation_allo": R_allo,
            "cube_corners_m": box_corners(centre, size, R), "cube_uncertainty": torch.full((len(centre),), 1e-3,
                                                                                           dtype=centre.dtype)}


def test_loss_terms_are_disentangled_with_the_ground_truth_ray():
    gt = random_boxes(8, seed=4)
    c, s, R = box_parameters(gt)
    R_allo = egocentric_to_allocentric(R, c)
    loss = CubeLoss(section("cube_loss", CubeLossConfig))
    exact = loss(_outputs_for(c, s, R_allo), {"bbox3d_cam": gt})
    for k in ("loss_center", "loss_size", "loss_rotation", "loss_chamfer"):
        assert exact[k].item() == pytest.approx(0.0, abs=1e-5), k
    assert exact["total"].item() == pytest.approx(1e-3, abs=1e-5)       # μ only

    # A sideways-shifted centre with the true allocentric rotation: the box turns with its ray, but the
    # centre term substitutes the ground-truth rotation itself, so it is the pure translation error.
    shift = torch.tensor([1.5, 0.0, 0.0], dtype=gt.dtype)
    moved = loss(_outputs_for(c + shift, s, R_allo), {"bbox3d_cam": gt})
    assert moved["loss_center"].item() == pytest.approx(1.5 / 3, rel=1e-4)
    assert moved["loss_size"].item() == pytest.approx(0.0, abs=1e-5)
    assert moved["loss_rotation"].item() == pytest.approx(0.0, abs=1e-5)
    assert moved["loss_chamfer"].item() > 0
    # A wrong size or rotation shows in its own term only.
    bigger = loss(_outputs_for(c, s * 1.2, R_allo), {"bbox3d_cam": gt})
    assert bigger["loss_size"].item() > 0 and bigger["loss_center"].item() == pytest.approx(0.0, abs=1e-5)
    turned = loss(_outputs_for(c, s, yaw_matrix(torch.full((8,), 0.3, dtype=gt.dtype)) @ R_allo), {"bbox3d_cam": gt})
    assert turned["loss_rotation"].item() > 0 and turned["loss_size"].item() == pytest.approx(0.0, abs=1e-5)
    # Uncertainty trades off: e^(−μ)·L + μ is smallest at μ = log(√2·L).
    out = _outputs_for(c + shift, s, R_allo)
    L = sum(moved[k] for k in ("loss_center", "loss_size", "loss_rotation", "loss_chamfer"))
    totals = [loss({**out, "cube_uncertainty": torch.full((8,), mu, dtype=gt.dtype)}, {"bbox3d_cam": gt})["total"]
              for mu in (0.1, math.log(1.414 * L.item()), 3.0)]
    assert totals[1] < totals[0] and totals[1] < totals[2]


def test_chamfer_is_symmetric_and_order_free():
    a = random_boxes(3, seed=5)
    b = a[:, torch.randperm(8)]
    assert torch.allclose(chamfer(a, b), torch.zeros(3, dtype=a.dtype), atol=1e-7)
    c = a + 0.1
    assert torch.allclose(chamfer(a, c), chamfer(c, a))


def tiny_cube_model(seed=0):
    torch.manual_seed(seed)
    return MoCA3DCube(build_model(TINY), TINY_CUBE)


def tiny_inputs(B=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    features = torch.randn(B, 8, 32, 32, generator=g)
    box = torch.tensor([[0.2, 0.3, 0.6, 0.7]]).expand(B, 4).clone()
    mask = torch.zeros(B, 512, 512, dtype=torch.bool)
    mask[:, :100] = True
    K = camera(B, 1242, 375).float()
    letterbox = torch.tensor([[512 / 1242, 0.0, 178.0, 0.0]]).expand(B, 4).clone()
    return features, box, mask, K, letterbox, torch.full((B,), 375 / 728.7)


def test_joint_model_trains_end_to_end():
    model = tiny_cube_model().train()
    x = tiny_inputs()
    out = model(*x)
    for k in ("corners_px", "depths_virtual", "decoder_feat", "cube_corners_m", "cube_uncertainty"):
        assert k in out and torch.isfinite(out[k]).all(), k
    assert out["cube_corners_m"].shape == (3, 8, 3)
    gt = random_boxes(3, seed=6).float()
    CubeLoss(section("cube_loss", CubeLossConfig))(out, {"bbox3d_cam": gt})["total"].backward()
    # The Cube loss reaches MoCA3D (joint fine-tuning) through corners, depths and the decoder feature.
    for name in ("moca.conv1x1.weight", "moca.prediction_heads.heads_dict.corner depths.2.weight",
                 "moca.transformer_decoder.layers.0.linear1.weight", "cube.roi_reduce.0.weight", "cube.mlp.1.weight"):
        grad = dict(model.named_parameters())[name].grad
        assert grad is not None and grad.abs().sum() > 0, name
    # The box is a valid cuboid for the IoU code.
    assert np.isfinite(box3d_iou(out["cube_corners_m"].detach().double().numpy(), gt.double().numpy())).all()


def test_checkpoint_keeps_the_reference_keys_and_adds_the_adapter(tmp_path):
    model = tiny_cube_model(seed=1).eval()
    path = save_checkpoint(tmp_path / "cube.safetensors", model, metadata={"epoch": "3"})
    keys = set(load_file(path))
    moca_keys = set(build_model(TINY).state_dict())
    assert moca_keys <= keys
    assert keys - moca_keys == {f"cube.{k}" for k in model.cube.state_dict()}
    meta = read_metadata(path)
    assert "moca3d.cube_config" in meta and meta["epoch"] == "3"
    assert has_cube_head(path) and not has_cube_head(save_checkpoint(tmp_path / "plain.safetensors", model.moca))

    # load_model reads the MoCA3D part; load_cube_model both, bit for bit.
    moca = load_model(path)
    for k, v in model.moca.state_dict().items():
        assert torch.equal(moca.state_dict()[k], v), k
    back = load_cube_model(path)
    assert back.cube.config == TINY_CUBE
    x = tiny_inputs(seed=2)
    with torch.no_grad():
        assert torch.equal(back(*x)["cube_corners_m"], model(*x)["cube_corners_m"])

    # A torch.save'd joint state dict without metadata: sizes from the shapes.
    state = {**model.moca.state_dict(), **{f"cube.{k}": v for k, v in model.cube.state_dict().items()}}
    torch.save(state, tmp_path / "joint.pth")
    assert load_cube_model(tmp_path / "joint.pth", nhead=2).cube.config.hidden == TINY_CUBE.hidden
    with pytest.raises(MocaError, match="no MoCA3D-Cube adapter weights"):
        load_cube_model(tmp_path / "plain.safetensors")
