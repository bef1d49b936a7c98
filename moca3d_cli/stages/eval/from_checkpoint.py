"""`moca3d eval --checkpoint CKPT --features DIR`: the network over the cached features of the evaluated
annotations, decoded by the post-processor every consumer shares (inference.run_batch, model/postprocess.py).

Under torchrun every rank runs the model on its own rows (rank::world, no padding) and rank 0 gathers,
so each instance is counted once. A MoCA3D-Cube checkpoint also gives its adapter's box.
"""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path

import numpy as np

from ...console import log, progress_bar
from ...data.samples import Samples
from ...errors import MocaError
from .predicted import Predicted


def from_checkpoint(samples: Samples, checkpoint: Path, features: Path, *, device: str, batch_size: int,
                    num_workers: int, nhead: int | None) -> Predicted | None:
    """The checkpoint's corners (letterbox frame), metric depths and, for MoCA3D-Cube, boxes for the rows
    whose images have features, on rank 0 (None elsewhere). `nhead`: the head count of a checkpoint that
    records no config."""
    from ...data.features import FeatureReader
    from ...distributed import init_distributed, shutdown_distributed

    reader = FeatureReader(features)
    model, rows = _load(samples, checkpoint, features, reader, nhead)
    d, dev = init_distributed(device)
    try:
        if rows.size < len(samples) and d.is_main:
            log(f"eval: {len(samples) - rows.size} annotations skipped: their images have no features in {features}")
        mine = rows[d.rank::d.world_size]
        arrays = _predict(model.to(dev), samples, reader, mine, batch_size, num_workers, dev, d.is_main)
        if d.enabled:
            mine, arrays = _gather_ranks(mine, arrays)
            if not d.is_main:
                return None
    finally:
        shutdown_distributed(d)
    order = np.argsort(mine)                      # back to the rows' order: deterministic output
    uv, depth, boxes = (None if a is None else a[order] for a in arrays)
    return Predicted(rows, uv, depth, cube_box_cam=boxes)


def _load(samples: Samples, checkpoint: Path, features: Path, reader, nhead: int | None):
    """The network (MoCA3D or MoCA3D-Cube, as the checkpoint holds) checked against the features, and the rows
    whose images have features."""
    from ...data.dataset import check_features_fit
    from ...model import load_network

    model = load_network(checkpoint, **({} if nhead is None else {"nhead": nhead}))
    check_features_fit(samples, reader, model.config.input_size, model.config.feature_channels,
                       prepared="the prepared artifact", features=features, network=str(checkpoint),
                       channels_hint="use the features it was trained on")
    rows = np.flatnonzero(reader.valid[samples.image_index])
    if not rows.size:
        raise MocaError(f"{features}: none of the {len(samples)} annotations to evaluate has features "
                        f"(their images failed in cache-features); nothing to score")
    return model, rows


def _predict(model, samples: Samples, reader, rows: np.ndarray, batch_size: int, num_workers: int, device,
             show_bar: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(corners (M, 8, 2) letterbox px, depths (M, 8) m, MoCA3D-Cube boxes (M, 8, 3) or None) for `rows`."""
    import torch
    from torch.utils.data import DataLoader, Subset

    from ...data.dataset import FeatureSamples
    from ...inference import run_batch
    from ...model import MoCA3DCube

    loader = DataLoader(Subset(FeatureSamples(samples, reader), rows.tolist()), batch_size=batch_size,
                        shuffle=False, num_workers=num_workers)
    cube = isinstance(model, MoCA3DCube)
    uv, depth, boxes = [np.zeros((0, 8, 2))], [np.zeros((0, 8))], [np.zeros((0, 8, 3))]
    with torch.inference_mode(), progress_bar(len(rows), "eval", "samples") if show_bar else nullcontext() as bar:
        for batch in loader:
            out = run_batch(model, batch, device)
            uv.append(out["corners_letterbox_px"])
            depth.append(out["depths_m"])
            if cube:
                boxes.append(out["cube_corners_m"])
            if bar is not None:
                bar.advance(len(batch["row"]))
    return np.concatenate(uv), np.concatenate(depth), np.concatenate(boxes) if cube else None


def _gather_ranks(mine: np.ndarray, arrays: tuple) -> tuple[np.ndarray, tuple]:
    """Every rank's rows and arrays, concatenated in rank order (each rank receives them all)."""
    import torch.distributed as dist

    gathered = [None] * dist.get_world_size()
    dist.all_gather_object(gathered, (mine, arrays))
    rows = np.concatenate([g[0] for g in gathered])
    return rows, tuple(None if arrays[i] is None else np.concatenate([g[1][i] for g in gathered])
                       for i in range(len(arrays)))
