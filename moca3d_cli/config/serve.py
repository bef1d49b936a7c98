"""The `serve:` recipe section (its ranges: ranges.py): torch-free, so that `moca3d serve --workers N`'s
supervisor process (which serves nothing itself) never loads torch."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional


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
    max_decoded_pixels: int   # decoded pixels all requests of a worker hold at once; wait, then 503 beyond
    head_timeout_s: float   # a connection's request head must be in within this (silent/slow-header clients)
    keep_alive_s: int   # an idle keep-alive connection is closed after this
    max_boxes: int   # boxes or detections per request
    request_timeout_s: float   # queue wait + network pass
    max_queue: int   # requests admitted (decoding, waiting or running) per worker; 503 beyond
    retry_after_s: int   # the Retry-After of a 503
    batch_wait_ms: float   # how long a batch waits for requests still being decoded
    max_batch_images: int   # images per backbone pass
    max_batch_boxes: int   # boxes per head pass (its memory grows with them)
    min_score: float   # JSON detections: keep score >= min_score
