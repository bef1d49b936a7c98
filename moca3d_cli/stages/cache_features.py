"""`moca3d cache-features`: prepared/ + DINOv3 checkpoint -> features/ (HDF5, one row per unique image).

Images are decoded and letterboxed in DataLoader workers while the main process runs the frozen
backbone. `--shard I/N` (or torchrun's RANK/WORLD_SIZE) computes a contiguous slice into its own
file; the last shard to finish (or `--merge`) joins them with a virtual dataset. `--resume`
continues a killed run from its progress record and gives the same bytes as an uninterrupted run.
"""

from __future__ import annotations

import contextlib
import functools
import multiprocessing as mp
import os
import re
import time
from pathlib import Path

import h5py
import torch

from ..artifacts import MANIFEST, input_ref, out_lock, read_manifest, write_manifest
from ..config.data import FeaturesConfig
from ..console import log, progress_bar
from ..data.features import (
    FEATURES_FILE,
    STORE_NAME,
    StoreWriter,
    check_compatible,
    merge_shards,
    pending_rows,
    progress_path,
    read_attrs,
    store_bytes,
    to_float16,
)
from ..data.images import LETTERBOX_RULE, LetterboxedImages, collate_images, worker_init
from ..data.paths import image_paths
from ..data.samples import SAMPLES_FILE, read_samples
from ..data.workers import exit_with
from ..errors import MocaError
from ..model.backbone import dtype_name, load_backbone
from ..sharding import (
    last_shard_merges,
    launcher_shard,
    parse_shard,
    shard_manifests,
    shard_rows,
    shard_stem,
    write_shard_manifest,
)

CUDA_BATCH = 16
MERGE_LOCK = ".merge.lock"




def _worker_context() -> str:
    # Workers forked from this process would inherit its OpenMP/OpenCV thread pools (a child can
    # deadlock in them) and the store's HDF5 handle with its lock (held past a kill, blocking --resume).
    methods = mp.get_all_start_methods()
    return "forkserver" if "forkserver" in methods else "spawn"


def _worker_init(run_pid: int, worker_id: int) -> None:
    worker_init(worker_id)
    exit_with(run_pid)  # a killed run must not leave its workers (and so the forkserver) behind


def _batches(rows: list[int], batch_size: int) -> list[list[int]]:
    return [rows[i:i + batch_size] for i in range(0, len(rows), batch_size)]


def _attrs(backbone, prepared_manifest: dict, cfg: FeaturesConfig, samples) -> dict:
    if samples.letterbox_px % backbone.patch_size:
        raise MocaError(f"prepared letterbox of {samples.letterbox_px} px (model.input_size when it was prepared): "
                        f"not a multiple of the backbone's patch size {backbone.patch_size}")
    grid = samples.letterbox_px // backbone.patch_size
    return {
        "schema": 1, "backbone": backbone.name, "backbone_family": backbone.family.name,
        "backbone_format": backbone.source_format, "checkpoint_sha256": backbone.checkpoint_sha256,
        "layer": backbone.family.layer, "image_size": samples.letterbox_px, "patch_size": backbone.patch_size,
        "grid": [grid, grid], "mean": list(backbone.family.mean), "std": list(backbone.family.std),
        "letterbox": LETTERBOX_RULE, "prepared_id": prepared_manifest["id"],
        "compute_dtype": dtype_name(backbone.dtype),
        "num_images": samples.num_images, "compression": cfg.compression,
    }


def _params(attrs: dict, skip_bad_images: bool) -> dict:
    """What decides the content of the store (not device, batch size, workers or sharding)."""
    keep = ("backbone", "backbone_family", "layer", "image_size", "mean", "std", "letterbox", "compute_dtype",
            "compression")
    return {**{k: attrs[k] for k in keep}, "skip_bad_images": skip_bad_images}


def _inputs(prepared: Path, backbone) -> list[dict]:
    return [input_ref("prepared", prepared, "prepared"),
            {"role": "backbone", "path": str(backbone.checkpoint), "id": "sha256:" + backbone.checkpoint_sha256}]


def _finish(out: Path, attrs: dict, inputs: list[dict], shard_infos: list[dict]) -> dict:
    bad = [b for s in shard_infos for b in s["bad"]]
    stats = {"images": attrs["num_images"], "computed": sum(s["computed"] for s in shard_infos),
             "bad_images": len(bad), "bad": bad, "bytes": sum(s["bytes"] for s in shard_infos),
             "seconds": round(sum(s["seconds"] for s in shard_infos), 3), "shards": len(shard_infos),
             "channels": shard_infos[0]["channels"], "grid": attrs["grid"]}
    skip = any(s["skip_bad_images"] for s in shard_infos)
    return write_manifest(out, "features", _params(attrs, skip), inputs, stats)


def merge(out: Path) -> dict:
    """Join the complete shards in `out` into features.h5 and write the artifact manifest."""
    out = Path(out)
    if not out.is_dir():
        raise MocaError(f"{out}: no such features directory")
    shards = shard_manifests(out, STORE_NAME)
    if not shards:
        raise MocaError(f"{out}: no complete shards (features-0000i-of-0000N.json) to merge")
    first = next(iter(shards.values()))
    count = first["num_shards"]
    attrs = merge_shards(out, count)
    manifest = _finish(out, attrs, first["inputs"], [shards[i] for i in range(count)])
    log(f"merged {count} shards: {attrs['num_images']} images -> {out / FEATURES_FILE}")
    return manifest


def _estimate(backbone, batch: int, size: int) -> float:
    """Seconds per image of the forward pass, timed on a blank batch after one warm-up."""
    x = torch.zeros(batch, 3, size, size)
    backbone.features(x)
    t0 = time.perf_counter()
    backbone.features(x)
    if backbone.device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t0) / batch


def run_cache_features_command(cfg: FeaturesConfig, prepared: Path | None, backbone: Path | None, out: Path, *,
                               shard: str | None, resume: bool, dry_run: bool, merge_only: bool) -> dict:
    """`moca3d cache-features`: `merge_only` joins the shards in `out`; otherwise compute (shard `I/N`).
    `backbone` may be a Hub id."""
    from ..hub import resolve_backbone

    if merge_only:
        return merge(out)
    if prepared is None or backbone is None:
        raise MocaError("--prepared and --backbone are required (except with --merge)")
    return run_cache_features(prepared, resolve_backbone(backbone), out, cfg, shard=parse_shard(shard),
                              resume=resume, dry_run=dry_run)


def run_cache_features(prepared: Path, backbone: Path, out: Path, cfg: FeaturesConfig,
                       shard: tuple[int, int] | None = None, resume: bool = False, dry_run: bool = False) -> dict:
    """Compute the features of every unique image of `prepared` (or of one shard). Returns the stats."""
    prepared, backbone_path, out = Path(prepared), Path(backbone), Path(out)
    shard = shard or launcher_shard() or (0, 1)
    # One writer per store: a second run on the same store (two --resume) stops at once, naming the first.
    # Shards of one store are written side by side, so each takes the lock of its own file, beside --out.
    lock = out if shard[1] == 1 else out.with_name(f"{out.name}.{shard_stem(STORE_NAME, *shard)}")
    with contextlib.nullcontext() if dry_run else out_lock(lock):
        return _run(prepared, backbone_path, out, cfg, shard, resume, dry_run)


def _run(prepared: Path, backbone_path: Path, out: Path, cfg: FeaturesConfig, shard: tuple[int, int], resume: bool,
         dry_run: bool) -> dict:
    prepared_manifest = read_manifest(prepared, "prepared")
    samples = read_samples(prepared)
    index, count = shard
    start, stop = shard_rows(samples.num_images, index, count)
    # every image this shard reads, kept inside the images root, checked before the backbone loads
    paths = image_paths(samples.images_root, samples.file_path[start:stop], str(prepared / SAMPLES_FILE),
                        samples.confine_symlinks)
    net, batch_size = _load_net(backbone_path, cfg)
    attrs = _attrs(net, prepared_manifest, cfg, samples)

    if dry_run:
        return _dry_run(net, cfg, batch_size, attrs, paths, shard, (start, stop), samples.num_images)
    if (out / MANIFEST).exists():
        if resume:
            manifest = read_manifest(out, "features")
            log(f"{out}: already complete ({manifest['stats'].get('images')} images)")
            return manifest["stats"]
        raise MocaError(f"{out}: already exists; choose another --out")
    return _fill(out, prepared, samples, net, paths, attrs, cfg, shard, resume, batch_size)


def _fill(out: Path, prepared: Path, samples, net, paths: list[Path], attrs: dict, cfg: FeaturesConfig,
          shard: tuple[int, int], resume: bool, batch_size: int) -> dict:
    """Compute (or continue) this shard's store under its lock, then publish it or its shard marker."""
    (index, count), stem = shard, shard_stem(STORE_NAME, *shard)
    start, stop = shard_rows(samples.num_images, index, count)
    store_path = out / f"{stem}.h5"
    _check_out(out, store_path, count, resume, attrs)
    inputs = _inputs(prepared, net)

    out.mkdir(parents=True, exist_ok=True)
    done_shard = out / f"{stem}.json" if count > 1 else None
    if done_shard is not None and done_shard.exists():
        log(f"{store_path.name}: shard already complete")
        return _maybe_merge(out, count)
    _open_store(store_path, prepared, [str(p) for p in samples.file_path[start:stop]], net, attrs, (start, stop), cfg)
    info = _compute(store_path, net, samples, paths, start, stop, batch_size, cfg)
    info.update(file=store_path.name, rows=[start, stop], num_shards=count, channels=net.embed_dim,
                attrs=attrs, inputs=inputs, skip_bad_images=cfg.skip_bad_images,
                bytes=store_path.stat().st_size)
    progress_path(store_path).unlink()
    if count == 1:
        _finish(out, attrs, inputs, [info])
    else:
        write_shard_manifest(out, stem, info)
    _summary(info, out)
    return _maybe_merge(out, count) if count > 1 else info


def _load_net(backbone_path: Path, cfg: FeaturesConfig):
    """The backbone on its device (torchrun: cuda:LOCAL_RANK) and the batch size it runs at."""
    device = cfg.device
    if device is None and "LOCAL_RANK" in os.environ and torch.cuda.is_available():
        device = f"cuda:{os.environ['LOCAL_RANK']}"
    net = load_backbone(backbone_path, device, cfg.dtype, cfg.backbone_family)
    batch_size = cfg.batch_size or (CUDA_BATCH if net.device.type == "cuda" else 1)
    log(f"backbone {net.name} ({net.source_format}, sha256 {net.checkpoint_sha256[:12]}) on {net.device}, "
        f"{dtype_name(net.dtype)}, batch {batch_size}")
    return net, batch_size


def _dry_run(net, cfg: FeaturesConfig, batch_size: int, attrs: dict, paths: list[Path], shard: tuple[int, int],
             rows: tuple[int, int], n_all: int) -> dict:
    """What the shard would read, write and take, without computing anything."""
    (index, count), (start, stop) = shard, rows
    grid = tuple(attrs["grid"])
    missing = sum(not p.is_file() for p in paths)
    per_image = _estimate(net, batch_size, attrs["image_size"])
    size = store_bytes(stop - start, net.embed_dim, grid)
    log(f"cache-features dry run: {stop - start} images (shard {index}/{count} of {n_all}), {missing} missing; "
        f"{size / 2**30:.2f} GiB on disk ({net.embed_dim}x{grid[0]}x{grid[1]} float16 each); "
        f"~{per_image:.3g} s/img on {net.device} ({attrs['compute_dtype']}, batch {batch_size}) "
        f"= ~{per_image * (stop - start) / 3600:.2f} h")
    return {"images": stop - start, "missing": missing, "bytes": size, "seconds_per_image": per_image,
            "estimated_seconds": per_image * (stop - start)}


def _check_out(out: Path, store_path: Path, count: int, resume: bool, attrs: dict) -> None:
    """`out` holds nothing but this store's own files (with --resume) and compatible shards of the same count."""
    if store_path.exists() and not resume:
        raise MocaError(f"{out}: holds a started store ({store_path.name}); "
                        "pass --resume to continue it or choose another --out")
    siblings = [p for p in out.iterdir() if p.name != store_path.name] if out.exists() else []
    # Other shards of the same count (possibly being written right now by another process) may be here.
    ours = rf"\.?(features-\d{{5}}-of-{count:05d}\.(h5|json|progress\.json)|{MERGE_LOCK})(\.tmp-\d+)?"
    foreign = [p.name for p in siblings if count == 1 or not re.fullmatch(ours, p.name)]
    if foreign and not resume:
        raise MocaError(f"{out}: exists and holds {foreign[0]}; choose another --out")
    for other in siblings:
        if other.suffix == ".h5" and count > 1:
            # Shards of one store must agree; finding out at merge time would waste the run.
            stored = _sibling_attrs(other)
            if stored is not None:
                check_compatible(other, stored, attrs)


def _open_store(store_path: Path, prepared: Path, file_paths: list[str], net, attrs: dict, rows: tuple[int, int],
                cfg: FeaturesConfig) -> None:
    """A started store is checked to be this run's (settings and image list); otherwise an empty one is created."""
    if store_path.exists():
        check_compatible(store_path, _store_attrs(store_path), attrs)
        if _file_paths(store_path) != file_paths:
            raise MocaError(f"{store_path}: its image list differs from {prepared}; use another --out")
    else:
        StoreWriter.create(store_path, file_paths, net.embed_dim, tuple(attrs["grid"]),
                           {**attrs, "row_start": rows[0], "row_stop": rows[1]}, cfg.compression)


def _file_paths(store_path: Path) -> list[str]:
    with h5py.File(store_path, "r") as f:
        return f["file_path"].asstr()[...].tolist()


def _store_attrs(store_path: Path) -> dict:
    with h5py.File(store_path, "r") as f:
        return read_attrs(f)


def _sibling_attrs(store_path: Path) -> dict | None:
    """Attributes of another shard's store; None while its writer holds it (they never change after creation)."""
    try:
        with h5py.File(store_path, "r", locking=False) as f:
            return read_attrs(f)
    except OSError:
        return None


def _maybe_merge(out: Path, count: int) -> dict:
    return last_shard_merges(out, count, shard_manifests(out, STORE_NAME), out / MERGE_LOCK,
                             lambda: merge(out)["stats"])


def _compute(store_path: Path, net, samples, paths: list[Path], start: int, stop: int, batch_size: int,
             cfg: FeaturesConfig) -> dict:
    pending = pending_rows(store_path, stop - start)
    dataset = LetterboxedImages(paths, samples.width[start:stop], samples.height[start:stop],
                                samples.letterbox_px, net.family)
    loader = torch.utils.data.DataLoader(
        dataset, batch_sampler=_batches(pending, batch_size), collate_fn=collate_images, num_workers=cfg.num_workers,
        worker_init_fn=functools.partial(_worker_init, os.getpid()) if cfg.num_workers else None,
        pin_memory=net.device.type == "cuda",
        prefetch_factor=2 if cfg.num_workers else None,
        multiprocessing_context=_worker_context() if cfg.num_workers else None)
    t0 = time.perf_counter()
    computed = 0
    batches = iter(loader)
    writer = StoreWriter(store_path)
    startup = None
    try:
        with progress_bar(len(pending), "cache-features", unit="img") as bar:
            for rows, pixels, failed in batches:
                startup = time.perf_counter() - t0 if startup is None else startup
                if rows:
                    feats = net.features(pixels).cpu().numpy()
                    writer.write(rows, to_float16(feats, [str(paths[r]) for r in rows]))
                    computed += len(rows)
                writer.record(rows + list(failed), failed)
                bar.advance(len(rows) + len(failed), bad=len(writer.progress["failed"]))
    finally:
        writer.close()
    seconds = time.perf_counter() - t0
    failed = {int(r): msg for r, msg in writer.progress["failed"].items()}
    if failed and not cfg.skip_bad_images:
        names = "; ".join(failed[r] for r in sorted(failed)[:5])
        more = f" (and {len(failed) - 5} more)" if len(failed) > 5 else ""
        raise MocaError(f"{len(failed)} image(s) could not be used: {names}{more}. Fix them and rerun with --resume "
                        f"(only they are computed), or pass --skip-bad-images")
    bad = [{"file_path": str(samples.file_path[start + r]), "reason": failed[r]} for r in sorted(failed)]
    return {"computed": computed, "bad": bad, "seconds": seconds, "img_per_s": computed / max(seconds, 1e-9),
            "startup_seconds": startup or 0.0}


def _summary(info: dict, out: Path) -> None:
    log(f"cache-features: {info['computed']} images computed, {len(info['bad'])} skipped, "
        f"{info['bytes'] / 2**30:.3f} GiB, {info['img_per_s']:.2f} img/s -> {out}")
