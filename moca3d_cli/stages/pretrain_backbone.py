"""`moca3d pretrain-backbone`: the demo's tiny DINOv3-layout ViT, trained on our own synthetic renders.

MoCA3D reads a frozen *pretrained* backbone whose features already carry geometry; a random one
leaves the head little but the box. No real DINOv3 fits a 2-core CPU demo, so this trains a tiny ViT
in the DINOv3 layout on `moca3d synth` scenes with seeds >= 1000 (the demo's seeds are below 1000,
so it never sees a demo image) to predict, per cell of a grid finer than its patches, the dense
targets the renderer knows (geometry/surface_maps.py: object mask, offsets to the 8 canonical
corners, their virtual depths, the face normal, corner heatmaps) through one linear readout. The
readout is dropped; the ViT is written in the original facebookresearch/dinov3 `.pth` layout and
read back through `load_backbone`, the loader of real DINOv3 weights, which must reproduce the
trained network's features. It is not DINOv3 and knows nothing outside our renders.

  OUT/backbone.pth    the ViT (original layout, float16 tensors)
  OUT/report.json     its sha256, the config, the command, per-epoch losses, the read-back check
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from ..artifacts.provenance import sha256_file, shipped_file
from ..artifacts.writers import atomic_path, write_json
from ..config.demo import PretrainConfig
from ..console import log, progress_bar
from ..data.images import load_image_rgb, normalise_pixels
from ..data.synth_scenes import OMNI3D_DIR, SynthConfig, write_synth
from ..errors import MocaError
from ..geometry import letterbox, letterbox_image
from ..geometry.surface_maps import NUM_CHANNELS, channel_slices, scene_targets
from ..model.backbone_families import DINOV3
from ..recipe_loader import load_sections

RECIPE = "demo"
WEIGHTS_FILE = "backbone.pth"
REPORT_FILE = "report.json"
# The one `pipelines/demo.yaml` made, shipped in the package: OUT/backbone.pth and OUT/report.json renamed.
SHIPPED_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "demo_backbone.pth"
SHIPPED_REPORT = SHIPPED_WEIGHTS.with_suffix(".json")
# The loss weight of each target group (geometry/surface_maps.CHANNELS).
LOSS_WEIGHTS = {"fg": 1.0, "offsets": 4.0, "depths": 1.0, "normal": 1.0, "heat": 20.0}


def shipped_backbone() -> tuple[Path, dict]:
    """The packaged demo backbone and its report, after checking the file's sha256 against the report."""
    return shipped_file(SHIPPED_WEIGHTS, SHIPPED_REPORT, "the packaged demo backbone is missing (reinstall moca3d, or "
                        "run `moca3d pretrain-backbone` and use demo.backbone=random meanwhile)")


def load_config(recipe: str | Path = RECIPE, overrides: list[str] | None = None) -> PretrainConfig:
    return load_sections(recipe, overrides, {"pretrain": PretrainConfig})["pretrain"].validate()


def _scene_files(root: Path) -> list[dict]:
    """Every image of a synth folder with its objects' corners and centre depths, in image-id order."""
    images, objects = {}, {}
    for path in sorted((root / OMNI3D_DIR).glob("*_*.json")):
        data = json.loads(path.read_text())
        for im in data["images"]:
            images[im["id"]] = im
        for ann in data["annotations"]:
            objects.setdefault(ann["image_id"], []).append(ann)
    return [{"path": root / im["file_path"], "K": np.array(im["K"]), "width": im["width"], "height": im["height"],
             "corners": [np.array(a["bbox3D_cam"]) for a in objects.get(i, [])],
             "centre_z": [a["center_cam"][2] for a in objects.get(i, [])]} for i, im in sorted(images.items())]


def build_arrays(cfg: PretrainConfig, root: Path) -> tuple[torch.Tensor, torch.Tensor]:
    """(N, 3, S, S) uint8 letterboxed images and (N, C, cells, cells) float16 targets of a synth folder."""
    scenes = _scene_files(root)
    cells = cfg.image_size // cfg.patch_size * cfg.readout_up
    pixels = torch.empty((len(scenes), 3, cfg.image_size, cfg.image_size), dtype=torch.uint8)
    targets = torch.empty((len(scenes), NUM_CHANNELS, cells, cells), dtype=torch.float16)
    with progress_bar(len(scenes), "targets", unit="images") as bar:
        for i, scene in enumerate(scenes):
            lb = letterbox(scene["width"], scene["height"], cfg.image_size)
            pixels[i] = torch.from_numpy(letterbox_image(load_image_rgb(scene["path"]), lb)).permute(2, 0, 1)
            targets[i] = torch.from_numpy(scene_targets(scene["corners"], scene["centre_z"], scene["K"], lb, cells))
            bar.advance(1)
    return pixels, targets


def normalise(pixels_u8: torch.Tensor) -> torch.Tensor:
    """uint8 letterboxed batch -> the backbone input: the ViT is written in DINOv3's layout and read back as
    one, so it is trained on DINOv3's normalisation."""
    return normalise_pixels(pixels_u8, DINOV3)


def dense_loss(pred: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """Weighted sum of the target groups' losses; fg-only groups count the cells an object covers."""
    sl = channel_slices()
    target = target.float()
    fg = target[:, sl["fg"]]
    n_fg = fg.sum().clamp(min=1.0)
    parts = {"fg": F.binary_cross_entropy_with_logits(pred[:, sl["fg"]], fg),
             "heat": F.mse_loss(pred[:, sl["heat"]], target[:, sl["heat"]])}
    for name in ("offsets", "depths", "normal"):
        err = F.smooth_l1_loss(pred[:, sl[name]], target[:, sl[name]], reduction="none", beta=0.05)
        parts[name] = (err * fg).sum() / (n_fg * (sl[name].stop - sl[name].start))
    total = sum(LOSS_WEIGHTS[k] * v for k, v in parts.items())
    return total, {k: float(v.detach()) for k, v in parts.items()}


def _lr_at(cfg: PretrainConfig, step: int, total: int) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    done = (step - cfg.warmup_steps) / max(total - cfg.warmup_steps, 1)
    return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(done, 1.0)))


@torch.no_grad()
def evaluate(net, pixels: torch.Tensor, targets: torch.Tensor, batch_size: int) -> dict[str, float]:
    sums: dict[str, float] = {}
    for start in range(0, len(pixels), batch_size):
        _, parts = dense_loss(net(normalise(pixels[start:start + batch_size])), targets[start:start + batch_size])
        n = len(pixels[start:start + batch_size])
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + v * n
    return {k: v / len(pixels) for k, v in sums.items()}


def train_net(cfg: PretrainConfig, pixels: torch.Tensor, targets: torch.Tensor) -> tuple[object, list[dict]]:
    """The ViT + readout trained on all but the last `val_images`; per-epoch train and val losses."""
    from ..model.pretrain import PretrainNet, vit_config

    torch.manual_seed(cfg.seed)
    net = PretrainNet(vit_config(cfg.embed_dim, cfg.depth, cfg.num_heads, cfg.patch_size, cfg.num_register_tokens),
                      NUM_CHANNELS, cfg.readout_up)
    n_train = len(pixels) - cfg.val_images
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    steps_per_epoch = math.ceil(n_train / cfg.batch_size)
    total, step, history = steps_per_epoch * cfg.epochs, 0, []
    gen = torch.Generator().manual_seed(cfg.seed)
    for epoch in range(cfg.epochs):
        net.train()
        t0, running = time.process_time(), 0.0
        for batch in torch.randperm(n_train, generator=gen).split(cfg.batch_size):
            for group in opt.param_groups:
                group["lr"] = _lr_at(cfg, step, total)
            loss, _ = dense_loss(net(normalise(pixels[batch])), targets[batch])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
            opt.step()
            running += float(loss.detach())
            step += 1
        net.eval()
        val = evaluate(net, pixels[n_train:], targets[n_train:], cfg.batch_size)
        val_total = sum(LOSS_WEIGHTS[k] * v for k, v in val.items())
        history.append({"epoch": epoch + 1, "train_loss": running / steps_per_epoch, "val_loss": val_total,
                        "val": val, "cpu_s": time.process_time() - t0})
        log(f"epoch {epoch + 1}/{cfg.epochs}: train {running / steps_per_epoch:.4f}  val {val_total:.4f}  "
            + "  ".join(f"{k} {v:.4f}" for k, v in val.items()))
    return net, history


def _read_back_error(net, path: Path, pixels_u8: torch.Tensor) -> float:
    """Largest |feature difference| between the trained ViT and the file read by `load_backbone`."""
    from ..model.backbone import load_backbone

    backbone = load_backbone(path, device="cpu", dtype="fp32")
    x = normalise(pixels_u8)
    with torch.no_grad():
        ours = net.features(x)
    return float((backbone.features(x) - ours).abs().max() / ours.abs().max())


def run_pretrain(cfg: PretrainConfig, out: Path, command: str = "") -> dict:
    """Render the scenes, train, write OUT/backbone.pth and OUT/report.json; returns the report."""
    from ..model.pretrain import to_original_state_dict

    out = Path(out)
    t0 = time.process_time()
    with tempfile.TemporaryDirectory(prefix="moca3d_pretrain_") as tmp:
        write_synth(SynthConfig(images=cfg.images, seed=cfg.seed), Path(tmp) / "synth")
        pixels, targets = build_arrays(cfg, Path(tmp) / "synth")
    net, history = train_net(cfg, pixels, targets)
    out.mkdir(parents=True, exist_ok=True)
    weights = out / WEIGHTS_FILE
    # float16 halves the file (the shipped one must stay small); the loader computes in float32.
    with atomic_path(weights) as tmp_path:
        torch.save(to_original_state_dict(net.vit, torch.float16), tmp_path)
    error = _read_back_error(net, weights, pixels[-2:])
    if error > 0.02:
        raise MocaError(f"{weights}: read back through load_backbone, its features differ by {error:.3g} "
                        f"(relative) from the trained network's")
    report = {"sha256": sha256_file(weights), "bytes": weights.stat().st_size, "config": asdict(cfg),
              "command": command, "history": history,
              "read_back_max_rel_error": error, "cpu_s": time.process_time() - t0,
              "what": "a tiny ViT in the DINOv3 original .pth layout trained on moca3d synth renders "
                      f"(seed {cfg.seed}); not DINOv3"}
    write_json(out / REPORT_FILE, report)
    log(f"backbone: {weights} ({report['bytes']} bytes, sha256 {report['sha256']})")
    return report


# CI: the same path, tiny (seconds); it runs end to end but learns nothing useful.
QUICK = ("pretrain.images=12", "pretrain.val_images=2", "pretrain.epochs=1", "pretrain.batch_size=5",
         "pretrain.warmup_steps=1")


def run_pretrain_command(out: Path, quick: bool = False, recipe: str | Path = RECIPE,
                         overrides: list[str] | None = None) -> dict:
    """`moca3d pretrain-backbone`: the recipe's `pretrain:` section (+ --quick's sizes, + overrides)."""
    cfg = load_config(recipe, (list(QUICK) if quick else []) + list(overrides or []))
    parts = ["moca3d pretrain-backbone", f"--out {out}"] + ["--quick"] * quick + \
        ([f"--recipe {recipe}"] if str(recipe) != RECIPE else []) + list(overrides or [])
    return run_pretrain(cfg, out, command=" ".join(parts))
