"""The sections `moca3d train` reads besides the network's: `train:`, `aug:`, `loss:` and `cube_loss:`
(what each loss term is: model/losses.py, model/cube_loss.py)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from ..errors import MocaError


@dataclass
class TrainConfig:
    """The recipe's `train:` section."""

    seed: int
    epochs: int
    epoch_length: int  # annotations drawn per epoch (rounded up to whole optimizer steps)
    warmup_epochs: float
    batch_size: int  # per process and micro-batch
    effective_batch_size: int  # batch_size × accumulation × world size; accumulation follows
    lr: float
    weight_decay: float
    # First key that is a substring of a parameter name sets its LR multiplier.
    lr_multipliers: dict[str, float]
    # Besides 1-D tensors and biases, names containing these are not decayed (the reference's list).
    no_decay: list[str]
    clip_grad_norm: float
    ema_decay: float  # 0 disables the EMA
    amp: Literal["auto", "off", "bf16", "fp16"]
    device: str
    num_workers: int
    datasets: list[str]  # sources to use; empty = all
    # per epoch at most this many annotations of one image can be drawn (a random subset, new every
    # epoch; the reference's feature training caps at 4, `--max-cap`); None: no cap
    max_annotations_per_image: int | None
    train_split: str
    val_split: str
    val_samples: int
    val_batch_size: int
    # moca3d: the network on its own losses; cube: MoCA3D-Cube fine-tuned from --init on the Cube loss.
    task: Literal["moca3d", "cube"]

    def validate(self, source: str = "train") -> TrainConfig:
        """Raise a MocaError naming the first value the ranges (ranges.py, checked at load) do not cover."""
        cap = self.max_annotations_per_image
        if cap is not None and (isinstance(cap, bool) or not isinstance(cap, int) or cap < 1):
            raise MocaError(f"{source}: train.max_annotations_per_image must be an integer ≥ 1 or null, got {cap!r}")
        for name, scale in self.lr_multipliers.items():
            if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale > 0:
                raise MocaError(f"{source}: train.lr_multipliers.{name} must be > 0, got {scale!r}")
        # The world-size half of this rule is checked when the run starts (plan.py).
        if self.effective_batch_size % self.batch_size:
            raise MocaError(f"{source}: train.effective_batch_size {self.effective_batch_size} is not a multiple of "
                            f"train.batch_size {self.batch_size}; change one of them")
        return self


@dataclass
class AugConfig:
    """The recipe's `aug:` section: the feature-space augmentation data/augment.py applies."""

    enabled: bool
    flip_prob: float
    rotation_deg: float  # angle uniform in ±rotation_deg, positive = counter-clockwise on screen
    feature_noise_sigma: float  # N(0, σ²) on the raw features
    box_jitter_sigma: float  # N(0, σ²) on each normalised box coordinate
    noise_start_epoch: int  # noise and jitter from this (0-indexed) epoch on
    clamp_corners: bool  # rotated corner labels clamped to [0, 1] as the reference (L_fine target)


@dataclass
class LossConfig:
    """The recipe's `loss:` section (values in `pipelines/omni3d_paper.yaml`)."""

    schedule: Literal["reference", "paper"]
    start_coarse: float
    end_coarse: float
    start_fine: float
    end_fine: float
    start_depth: float
    end_depth: float
    warmup_threshold: float
    peak: float                   # weight of target-heatmap cells above `threshold`
    threshold: float
    sigma_scale: float            # Gaussian σ·√2 = sigma_scale × distance to the corners' mean …
    min_denom: float              # … with 2σ² floored at this (σ ≥ 1 heatmap cell)
    max_depth: float              # virtual-depth targets are clamped to [1e-4, max_depth]
    coarse_beta: float            # SmoothL1 β of each term
    fine_beta: float
    depth_beta: float
    # direct-regression head
    direct_weight_fine: float
    direct_weight_depth: float
    direct_beta: float


@dataclass
class CubeLossConfig:
    """The recipe's `cube_loss:` section (model/cube_loss.py)."""

    uncertainty_scale: float  # the reference's √2 on e^(−μ)·L
    center_weight: float
    size_weight: float
    rotation_weight: float
    chamfer_weight: float
