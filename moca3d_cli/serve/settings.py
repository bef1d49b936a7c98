"""The `serve:` recipe section and its checks: torch-free, so that `moca3d serve --workers N`'s supervisor
process (which serves nothing itself) never loads torch."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from ..errors import MocaError


@dataclass
class ServeConfig:
    """The `serve:` recipe section (every key overridable as serve.KEY=VALUE)."""

    host: str   # another address than loopback needs --token or --no-auth
    port: int
    workers: int   # processes, one model copy each
    device: Optional[str]   # None: CUDA when available
    dtype: str   # backbone compute dtype, as `cache-features`
    threads: Optional[int]   # torch threads; None: the free cores shared among workers x model_threads
    model_threads: int   # threads per worker running batches, side by side on one model copy
    max_request_bytes: int   # the whole request body
    max_image_pixels: int   # width x height from the image header
    max_boxes: int   # boxes or detections per request
    request_timeout_s: float   # queue wait + network pass
    max_queue: int   # requests admitted (decoding, waiting or running) per worker; 503 beyond
    retry_after_s: int   # the Retry-After of a 503
    batch_wait_ms: float   # how long a batch waits for requests still being decoded
    max_batch_images: int   # images per backbone pass
    max_batch_boxes: int   # boxes per head pass (its memory grows with them)
    min_score: float   # JSON detections: keep score >= min_score


def check_config(cfg: ServeConfig) -> ServeConfig:
    """Every limit positive: a zero or negative one would refuse everything or nothing."""
    for key in ("max_request_bytes", "max_image_pixels", "max_boxes", "request_timeout_s", "max_queue",
                "max_batch_images", "max_batch_boxes", "workers", "model_threads"):
        if not getattr(cfg, key) > 0:
            raise MocaError(f"serve.{key} = {getattr(cfg, key)}: must be positive")
    if cfg.batch_wait_ms < 0 or cfg.retry_after_s < 0:
        raise MocaError("serve.batch_wait_ms and serve.retry_after_s must be ≥ 0")
    if not 0 < cfg.port < 65536:
        raise MocaError(f"serve.port = {cfg.port}: not a TCP port (1..65535)")
    return cfg
