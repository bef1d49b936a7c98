"""The allowed range of every numeric recipe key, one table for all sections.

`recipe_loader.load_sections` checks each section it builds against `RANGES`, so a value out of its
range ends at load time in one line naming `section.KEY` and the range. Rules that tie several keys
together (d_model divisible by nhead, roi_erase_min ≤ roi_erase_max, ...) stay with their dataclass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import MocaError


@dataclass(frozen=True)
class Range:
    """An interval of allowed values; `None` leaves that side open to infinity."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False      # low itself not allowed
    high_open: bool = False     # high itself not allowed

    def __contains__(self, value: float) -> bool:
        # NaN compares false everywhere, so it is outside every range.
        if self.low is not None and not (value > self.low if self.low_open else value >= self.low):
            return False
        if self.high is not None and not (value < self.high if self.high_open else value <= self.high):
            return False
        return not math.isnan(value)

    def __str__(self) -> str:
        if self.high is None:
            return f"{'>' if self.low_open else '≥'} {self.low:g}"
        return f"in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}{')' if self.high_open else ']'}"


POSITIVE, AT_LEAST_0, AT_LEAST_1 = Range(0, low_open=True), Range(0), Range(1)
FRACTION, FRACTION_BELOW_1 = Range(0, 1), Range(0, 1, high_open=True)

_LOSS_WEIGHTS = ("start_coarse", "end_coarse", "start_fine", "end_fine", "start_depth", "end_depth",
                 "direct_weight_fine", "direct_weight_depth")

RANGES: dict[str, dict[str, Range]] = {
    "model": {**dict.fromkeys(("feature_channels", "d_model", "nhead", "encoder_layers", "decoder_layers",
                               "dim_feedforward", "input_size", "patch_size", "heatmap_size", "direct_roi_size",
                               "direct_compress_channels", "direct_hidden"), AT_LEAST_1),
              **dict.fromkeys(("dropout", "box_prior_dropout", "token_mask_prob", "mask_block_prob"), FRACTION)},
    "cube": {**dict.fromkeys(("roi_size", "roi_channels", "hidden"), AT_LEAST_1),
             **dict.fromkeys(("dropout", "roi_erase_prob"), FRACTION),
             "roi_erase_min": Range(0, 1, low_open=True), "roi_erase_max": Range(0, 1, low_open=True)},
    "train": {"epochs": AT_LEAST_1, "epoch_length": AT_LEAST_1, "warmup_epochs": AT_LEAST_0,
              "batch_size": AT_LEAST_1, "effective_batch_size": AT_LEAST_1, "lr": POSITIVE,
              "weight_decay": FRACTION_BELOW_1, "clip_grad_norm": AT_LEAST_0, "ema_decay": FRACTION_BELOW_1,
              "num_workers": AT_LEAST_0, "val_samples": AT_LEAST_1, "val_batch_size": AT_LEAST_1,
              "max_annotations_per_image": AT_LEAST_1},
    "aug": {"flip_prob": FRACTION, "rotation_deg": Range(0, 180), "feature_noise_sigma": AT_LEAST_0,
            "box_jitter_sigma": AT_LEAST_0, "noise_start_epoch": AT_LEAST_0},
    # SmoothL1 takes β ≥ 0 (0 is L1); the weight ramp divides by 1 − warmup_threshold.
    "loss": {**dict.fromkeys(_LOSS_WEIGHTS, AT_LEAST_0), "warmup_threshold": FRACTION_BELOW_1,
             "peak": AT_LEAST_0, "threshold": FRACTION, "sigma_scale": POSITIVE, "min_denom": POSITIVE,
             "max_depth": POSITIVE,
             **dict.fromkeys(("coarse_beta", "fine_beta", "depth_beta", "direct_beta"), AT_LEAST_0)},
    "cube_loss": dict.fromkeys(("uncertainty_scale", "center_weight", "size_weight", "rotation_weight",
                                "chamfer_weight"), AT_LEAST_0),
    "features": {"batch_size": AT_LEAST_1, "num_workers": AT_LEAST_0},
    "eval": {"batch_size": AT_LEAST_1, "num_workers": AT_LEAST_0, "baseline_height_m": POSITIVE,
             "match_iou": FRACTION, "cuboid_tol_deg": AT_LEAST_0, "min_score": FRACTION,
             "ap_truncation_max": Range(0, 1, low_open=True), "ap_visibility_min": FRACTION_BELOW_1,
             "ap_min_height_frac": AT_LEAST_0, "ap_max_height_frac": POSITIVE, "ap_max_depth_m": POSITIVE},
    # A picture reduced below 64 px is no picture (max_side_px=-5 once predicted from 1x1 pixels).
    "predict": {"batch_size": AT_LEAST_1, "decode_workers": AT_LEAST_0, "control_thickness_px": AT_LEAST_1,
                "max_side_px": Range(64), "max_pixels": AT_LEAST_1, "max_file_mb": POSITIVE,
                "head_memory_mb": POSITIVE, "max_boxes_per_image": AT_LEAST_1},
    # A zero limit would refuse every request; a negative wait or Retry-After means nothing.
    "serve": {"port": Range(1, 65535), "request_timeout_s": POSITIVE, "head_timeout_s": POSITIVE,
              **dict.fromkeys(("workers", "threads", "model_threads", "max_request_bytes", "max_image_pixels",
                               "max_boxes", "max_queue", "max_batch_images", "max_batch_boxes",
                               "max_decoded_pixels", "keep_alive_s"), AT_LEAST_1),
              **dict.fromkeys(("retry_after_s", "batch_wait_ms"), AT_LEAST_0)},
}


def check_value(section: str, key: str, value, source: str) -> None:
    """`section.key` holds a value in its range, if it has one (None, a key's "unset", passes)."""
    allowed = RANGES.get(section, {}).get(key)
    if allowed is not None and value is not None and value not in allowed:
        raise MocaError(f"{source}: {section}.{key} must be {allowed}, got {value:g}")


def check_ranges(cfg, section: str, source: str) -> None:
    """Every key of a `section` dataclass that has a range holds a value in it."""
    for key in RANGES.get(section, {}):
        check_value(section, key, getattr(cfg, key), source)
