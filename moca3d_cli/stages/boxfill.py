"""`moca3d boxfill`: SAM2 tight boxes for the annotations without one, as a versioned `boxes` artifact.

The work is every image that has an annotation without `bbox2D_tight`, in input-file then image-table
order; one SAM2 encoder pass per image and its prompts decoded as a batch. `--shard I/N` (or torchrun's
RANK/WORLD_SIZE) takes a contiguous slice of those images. Each finished image is appended as one line
to the shard's part file (`boxes[-0000i-of-0000N].part.jsonl`), flushed, so a killed run resumes after
its last complete line. A finished shard writes `boxes-0000i-of-0000N.json`; the last one to finish (or
`--merge`) joins the parts into `boxes.h5` and writes the manifest. `prepare --boxes DIR` reads it.
"""

from __future__ import annotations

import json
import os
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from ..artifacts import MANIFEST, input_ref, read_manifest, write_manifest
from ..artifacts.writers import json_line, json_text, open_append, write_atomic
from ..boxfill.boxes import (
    BOXES_FILE,
    PROMPT_RULE,
    BoxTable,
    ImageWork,
    Sam2BoxFiller,
    fill_image,
    missing_box_work,
    write_box_table,
)
from ..console import log, progress_bar
from ..data.omni3d import SPLITS, no_gc
from ..data.paths import image_path
from ..errors import MocaError
from ..sharding import (
    last_shard_merges,
    launcher_shard,
    parse_shard,
    shard_manifests,
    shard_rows,
    shard_stem,
    write_shard_manifest,
)
from .prepare import read_inputs

NAME = "boxes"          # a shard's files: boxes-0000i-of-0000N.part.jsonl, its marker boxes-0000i-of-0000N.json


@dataclass
class BoxfillConfig:
    """What `moca3d boxfill` is asked for besides its inputs (no recipe values: SAM2 decides the boxes)."""

    device: Optional[str] = None
    splits: list[str] = field(default_factory=lambda: list(SPLITS))
    sam2_config: Optional[str] = None          # plain-YAML config of an original checkpoint, if not `<stem>.yaml`
    dry_run_images: int = 3


def _part(out: Path, stem: str) -> Path:
    return out / f"{stem}.part.jsonl"


def _device(cfg: BoxfillConfig) -> str | None:
    """Under torchrun each process takes the GPU of its local rank."""
    import torch

    local = os.environ.get("LOCAL_RANK")
    if local is not None and cfg.device in (None, "cuda") and torch.cuda.is_available():
        return f"cuda:{local}"
    return cfg.device


def _params(filler: Sam2BoxFiller) -> dict:
    """What decides the boxes besides the inputs (not device, sharding or resumes)."""
    return {"prompt": PROMPT_RULE, "inclusive_end": filler.inclusive_end,
            "dynamic_multimask": filler.predictor.dynamic_multimask}


def _header(params: dict, inputs: list[dict], shard: tuple[int, int], rows: tuple[int, int]) -> dict:
    header = {"params": params, "inputs": sorted([i["role"], i["id"]] for i in inputs), "shard": list(shard),
              "rows": list(rows)}
    return json.loads(json_text(header, indent=None))  # as a part file gives it back, to compare on resume


def _record(index: int, work: ImageWork, boxes, ok, scores) -> bytes:
    rec = {"i": index, "file": work.file_name, "file_path": work.file_path, "image_id": work.image_id,
           "ann_id": work.ann_id.tolist(), "box": np.asarray(boxes).tolist(), "ok": np.asarray(ok).tolist(),
           "score": [None if np.isnan(s) else float(s) for s in scores]}
    return json_line(rec).encode()


def read_part(path: Path) -> tuple[dict, list[dict], int]:
    """(header, complete records, bytes they span): a line a kill cut short is not trusted."""
    data = path.read_bytes()
    end = data.rfind(b"\n") + 1
    lines = data[:end].splitlines()
    try:
        header = json.loads(lines[0])["header"]
        records = [json.loads(line) for line in lines[1:]]
    except (IndexError, KeyError, ValueError):
        raise MocaError(f"{path}: not a boxfill part file (unreadable line); remove it and rerun") from None
    return header, records, end


def _table(records: list[dict]) -> BoxTable:
    parts = []
    for r in records:
        n = len(r["ann_id"])
        score = np.array([np.nan if s is None else s for s in r["score"]], dtype=np.float32)
        parts.append(BoxTable(np.full(n, r["file"]), np.asarray(r["ann_id"], dtype=np.int64),
                              np.full(n, r["image_id"], dtype=np.int64), np.full(n, r["file_path"]),
                              np.asarray(r["box"], dtype=np.float64).reshape(n, 4), np.asarray(r["ok"], dtype=bool),
                              score))
    return BoxTable.concat(parts)


def _stats(table: BoxTable, images: int, seconds: float) -> dict:
    return {"images": images, "annotations": len(table), "ok": int(table.ok.sum()),
            "failed": int((~table.ok).sum()), "prompted": int(np.isfinite(table.score).sum()),
            "seconds": round(seconds, 3), "seconds_per_image": round(seconds / max(images, 1), 4)}


def _publish(out: Path, records: list[dict], params: dict, inputs: list[dict], seconds: float, shards: int) -> dict:
    """boxes.h5 from all records (in work order), then the manifest, written last."""
    table = _table(records)
    sam2 = next(i for i in inputs if i["role"] == "sam2")
    write_box_table(out / BOXES_FILE, table, {"schema": 1, "checkpoint_sha256": sam2["id"].removeprefix("sha256:"),
                                              "checkpoint": sam2["path"], "prompt_rule": params["prompt"]})
    stats = {**_stats(table, len(records), seconds), "shards": shards}
    return write_manifest(out, "boxes", params, inputs, stats)


def _check_out(out: Path, stem: str, count: int, resume: bool) -> None:
    """Refuse an --out that holds anything but this run's (or its sibling shards') files, unless resuming."""
    if not out.exists():
        return
    part = _part(out, stem)
    if part.exists() and not resume:
        raise MocaError(f"{out}: holds a started run ({part.name}); pass --resume to continue it or choose another "
                        "--out")
    ours = rf"\.?boxes-\d{{5}}-of-{count:05d}\.(part\.jsonl|json)(\.tmp-\d+)?"
    foreign = [p.name for p in out.iterdir() if p != part and (count == 1 or not re.fullmatch(ours, p.name))]
    if foreign and not resume:
        raise MocaError(f"{out}: exists and holds {foreign[0]}; choose another --out")


def _load(cfg: BoxfillConfig, omni3d: list, sam2: Path) -> tuple[list, list[ImageWork], list[dict]]:
    with no_gc():
        files = read_inputs(omni3d, cfg.splits)
    work = [w for f in files for w in missing_box_work(f)]
    inputs = [input_ref(f.name, f.path) for f in files] + [input_ref("sam2", sam2)]
    return files, work, inputs


def run_boxfill_command(omni3d: list | None, images_root: Path | None, sam2: Path | None, out: Path, *,
                        device: str | None, sam2_config: Path | None, splits: list[str] | None, shard: str | None,
                        resume: bool, dry_run: bool, merge_only: bool) -> dict:
    """`moca3d boxfill`: `merge_only` joins the shards in `out`; otherwise complete the boxes (shard `I/N`)."""
    if merge_only:
        return merge(out)
    if not omni3d or images_root is None or sam2 is None:
        raise MocaError("--omni3d, --images-root and --sam2 are required (except with --merge)")
    cfg = BoxfillConfig(device=device, sam2_config=str(sam2_config) if sam2_config else None)
    if splits:
        cfg.splits = list(splits)
    return run_boxfill(cfg, omni3d, images_root, sam2, out, shard=parse_shard(shard), resume=resume, dry_run=dry_run)


def run_boxfill(cfg: BoxfillConfig, omni3d: list, images_root: Path, sam2: Path, out: Path, *,
                shard: tuple[int, int] | None = None, resume: bool = False, dry_run: bool = False) -> dict:
    """Complete the missing tight boxes of `omni3d` with SAM2 checkpoint `sam2` into `out`. Returns the stats."""
    images_root, sam2, out = Path(images_root), Path(sam2), Path(out)
    if not cfg.splits or set(cfg.splits) - set(SPLITS):
        raise MocaError(f"--splits {' '.join(cfg.splits)}: choose among {', '.join(SPLITS)}")
    if not images_root.is_dir():
        raise MocaError(f"{images_root}: --images-root is not a folder (the folder file_path is relative to)")
    if not sam2.exists():  # before reading the annotation files, which is long at Omni3D scale
        raise MocaError(f"{sam2}: --sam2 checkpoint not found")
    index, count = shard or launcher_shard() or (0, 1)
    stem = shard_stem(NAME, index, count)
    if not dry_run:
        if (out / MANIFEST).exists():
            if resume:
                log(f"{out}: already complete")
                return read_manifest(out, "boxes")["stats"]
            raise MocaError(f"{out}: already exists; choose another --out")
        _check_out(out, stem, count, resume)
        if count > 1 and (out / f"{stem}.json").exists():
            log(f"{stem}.json: shard already complete")
            return _maybe_merge(out, count)
    _, work, inputs = _load(cfg, omni3d, sam2)
    start, stop = shard_rows(len(work), index, count)
    for w in work[start:stop]:  # a file_path out of the root stops the run before SAM2 loads
        image_path(images_root, w.file_path, f"{w.file_name}: image id {w.image_id}")
    filler = Sam2BoxFiller(sam2, device=_device(cfg), config_path=cfg.sam2_config)
    log(f"SAM2 {sam2.name} (sha256 {filler.checkpoint_sha256[:12]}) on {filler.predictor.device}: "
        f"{stop - start} images with missing tight boxes (shard {index}/{count} of {len(work)})")
    if dry_run:
        return _dry_run(cfg, filler, work[start:stop], images_root)
    params = _params(filler)
    header = _header(params, inputs, (index, count), (start, stop))
    out.mkdir(parents=True, exist_ok=True)
    records, seconds = _compute(_part(out, stem), header, work, start, stop, filler, images_root)
    if count == 1:
        manifest = _publish(out, records, params, inputs, seconds, 1)
        log(f"boxfill: {manifest['stats']['ok']} of {manifest['stats']['annotations']} boxes from "
            f"{len(records)} images -> {out}")
        return manifest["stats"]
    write_shard_manifest(out, stem, {**header, "inputs_full": inputs, "seconds": seconds, "images": len(records)})
    return _maybe_merge(out, count)


def _compute(part: Path, header: dict, work: list[ImageWork], start: int, stop: int, filler,
             images_root: Path) -> tuple[list[dict], float]:
    """Fill the images of [start, stop) not yet in `part`, one flushed line each. Returns all records."""
    records = []
    if part.exists():
        stored, records, end = read_part(part)
        if stored != header:
            raise MocaError(f"{part}: was started with other inputs, SAM2 settings or sharding; "
                            "use the same ones with --resume, or another --out")
        if [r["i"] for r in records] != list(range(start, start + len(records))):
            raise MocaError(f"{part}: its records are not the images {start}.. in order; remove it and rerun")
        os.truncate(part, end)
        log(f"{part.name}: resuming after {len(records)} of {stop - start} images")
    else:
        write_atomic(part, json_text({"header": header}, indent=None) + "\n")
    t0 = time.perf_counter()
    with open_append(part, binary=True) as fh, progress_bar(stop - start - len(records), "boxfill", unit="img") as bar:
        for k in range(start + len(records), stop):
            w = work[k]
            line = _record(k, w, *fill_image(filler, images_root, w))
            fh.write(line)
            fh.flush()  # in the OS's hands: a killed process loses nothing written so far
            records.append(json.loads(line))
            bar.advance(1)
    return records, time.perf_counter() - t0


def _dry_run(cfg: BoxfillConfig, filler, work: list[ImageWork], images_root: Path) -> dict:
    """Time SAM2 on the first few images that have prompts (after one warm-up) and extrapolate."""
    prompted = [w for w in work if w.valid.any()]
    sample = prompted[:cfg.dry_run_images + 1]
    if not sample:
        log("boxfill dry run: no image has a missing tight box to complete")
        return {"images": len(work), "seconds_per_image": 0.0, "estimated_seconds": 0.0}
    fill_image(filler, images_root, sample[0])  # warm-up: first-call allocations are not the steady rate
    timed = sample[1:] or sample
    t0 = time.perf_counter()
    for w in timed:
        fill_image(filler, images_root, w)
    per_image = (time.perf_counter() - t0) / len(timed)
    prompts = sum(int(w.valid.sum()) for w in work)
    log(f"boxfill dry run: {len(work)} images, {prompts} prompts ({prompts / max(len(work), 1):.1f} per image); "
        f"SAM2 measured {per_image:.3g} s/image on {filler.predictor.device} over {len(timed)} images "
        f"(~{sum(int(w.valid.sum()) for w in timed) / len(timed):.1f} prompts each) "
        f"= ~{per_image * len(work) / 3600:.2f} h for these images")
    return {"images": len(work), "prompts": prompts, "seconds_per_image": per_image, "timed_images": len(timed),
            "estimated_seconds": per_image * len(work)}


def merge(out: Path) -> dict:
    """Join the complete shards in `out` into boxes.h5 and write the artifact manifest. Returns the stats."""
    out = Path(out)
    if not out.is_dir():
        raise MocaError(f"{out}: no such boxes directory")
    shards = shard_manifests(out, NAME)
    if not shards:
        raise MocaError(f"{out}: no complete shards (boxes-0000i-of-0000N.json) to merge")
    count = next(iter(shards.values()))["shard"][1]
    missing = [i for i in range(count) if i not in shards]
    if missing:
        raise MocaError(f"{out}: shards {', '.join(map(str, missing[:10]))} of {count} are not complete; run them "
                        f"with --shard I/{count} (--resume continues a started one), then merge")
    first = shards[0]
    records, expect = [], 0
    for i in range(count):
        s, stem = shards[i], shard_stem(NAME, i, count)
        if s["params"] != first["params"] or s["inputs"] != first["inputs"]:
            raise MocaError(f"{out / f'{stem}.json'}: made with other inputs or SAM2 settings than shard 0")
        _, recs, _ = read_part(_part(out, stem))
        if s["rows"][0] != expect or len(recs) != s["rows"][1] - s["rows"][0]:
            raise MocaError(f"{_part(out, stem)}: holds {len(recs)} images for rows {s['rows']}; rerun that shard")
        records += recs
        expect = s["rows"][1]
    seconds = sum(s["seconds"] for s in shards.values())
    manifest = _publish(out, records, first["params"], first["inputs_full"], seconds, count)
    log(f"merged {count} shards: {manifest['stats']['annotations']} boxes on {len(records)} images -> {out}")
    return manifest["stats"]


def _maybe_merge(out: Path, count: int) -> dict:
    def merged() -> dict:
        if (out / MANIFEST).exists():  # another shard merged between our count and the lock
            return read_manifest(out, "boxes")["stats"]
        return merge(out)

    # the lock sits beside, not in, the artifact: its manifest lists what is in it
    return last_shard_merges(out, count, shard_manifests(out, NAME), out.parent / f".{out.name}.merge.lock",
                             merged)

