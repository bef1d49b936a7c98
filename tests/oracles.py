"""Inverses and reference paths that only the tests need: each checks a function of moca3d_cli against
an independent way to the same result."""

import torch

from moca3d_cli.data.augment import hflip_labels
from moca3d_cli.geometry.rotation import ray_yaw, yaw_matrix


def matrix_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """(…, 3, 3) -> (…, 6): its first two rows; the inverse of `rotation_6d_to_matrix` on rotations."""
    return R[..., :2, :].reshape(*R.shape[:-2], 6)


def egocentric_to_allocentric(R_ego: torch.Tensor, centre: torch.Tensor) -> torch.Tensor:
    """Inverse of `allocentric_to_egocentric`."""
    return yaw_matrix(ray_yaw(centre)).transpose(-1, -2) @ R_ego


def hflip(sample: dict) -> dict:
    """Mirror features, padding mask and labels left-right, one sample at a time (the batched path folds
    the mirror into its sampling matrix)."""
    out = hflip_labels(sample)
    out["features"] = sample["features"].flip(-1)
    out["padding_mask"] = sample["padding_mask"].flip(-1)
    return out


def sam2_hf_folder(original_pt, out_dir):
    """An original SAM2 checkpoint written as the Hugging Face folder `Sam2Model.from_pretrained` loads."""
    from moca3d_cli.boxfill.sam2_checkpoint import hf_model_from_original

    hf_model_from_original(original_pt).save_pretrained(out_dir)
    return out_dir
