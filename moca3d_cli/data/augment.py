"""Feature-space augmentation for training on cached DINOv3 maps (docs/train.md; what differs from the
reference: docs/differences.md).

A sample is a dict of tensors: `features` (C, h, w) float, `padding_mask` (S, S) bool (True =
padding), `corners_norm` (8, 2), `depth_virtual` (8,), `box_norm` (4,) x1,y1,x2,y2, all in [0, 1]
of the square letterbox frame. The feature map covers the same frame, so normalised coordinate x
sits at grid coordinate 2x − 1 of `affine_grid` (align_corners=False) and one rotation moves both.

Order as the reference: rotation, flip, then (from `noise_start_epoch`) feature noise and box jitter.

The work is split in two so the data pipeline keeps up with training (a 1024×32×32 map costs
milliseconds per sample to turn and to noise on a CPU core, sample by sample):
- `FeatureAugment` runs per sample in the DataLoader workers: it draws every random number from the
  sample's `torch.Generator` (angle, flip, noise seed, jitter), applies them to the labels and
  records them in `aug_*` fields. The features stay as stored (float16) and the padding mask stays
  as the letterbox rectangle `pad_box` (pad_left, pad_top, new_w, new_h).
- `apply_batch` runs after collate, on the training device: one `grid_sample` turns and mirrors all
  feature maps of the batch, the turned 512² padding masks come from the letterbox rectangles through
  the same matrices (`letterbox_masks`), and the noise comes from a generator of the device seeded
  per sample with the drawn seed (so its values depend on the device type, CPU or CUDA).
So a sample's augmentation is still a pure function of its seed — the same in any DataLoader worker,
with any number of workers, after resume. `augment_sample` is the two halves on one sample.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor

import torch
import torch.nn.functional as F

from ..config.train import AugConfig
from ..geometry import FLIP_INDEX, canonical_order

_FLIP = torch.as_tensor(FLIP_INDEX)
# Fields `FeatureAugment` adds for `apply_batch`; they never reach the model or the loss.
AUG_KEYS = ("aug_rotate", "aug_angle", "aug_flip", "aug_noise_seed", "aug_noise_sigma")


def hflip_labels(sample: dict) -> dict:
    """Mirror the labels left-right; corners and depths re-indexed so the bottom/top quartets stay sorted by u."""
    out = dict(sample)
    corners = sample["corners_norm"].clone()
    corners[:, 0] = 1.0 - corners[:, 0]
    out["corners_norm"] = corners[_FLIP]
    out["depth_virtual"] = sample["depth_virtual"][_FLIP]
    x1, y1, x2, y2 = sample["box_norm"].unbind(-1)
    out["box_norm"] = torch.stack([1.0 - x2, y1, 1.0 - x1, y2])
    return out


def _rotation(angle_deg: float) -> torch.Tensor:
    """2×2 matrix turning points counter-clockwise on screen (image y points down)."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return torch.tensor([[c, s], [-s, c]], dtype=torch.float32)


def rotate_points(points_norm: torch.Tensor, angle_deg: float) -> torch.Tensor:
    """(…, 2) normalised points turned about the frame centre (0.5, 0.5), like `rotate` turns the map."""
    rot = _rotation(angle_deg).to(points_norm.dtype)
    return (points_norm - 0.5) @ rot.T + 0.5


def _theta(angles_deg, flips) -> torch.Tensor:
    """(B, 2, 3) `affine_grid` matrices: rotation by each angle, then a left-right mirror where flipped.

    affine_grid maps output coordinates to input coordinates: the inverse rotation (its transpose).
    Mirroring the output negates its x, i.e. the first column. affine_grid's base grid is exactly
    symmetric in x, so this gives bit for bit the mirror of the turned map.
    """
    thetas = []
    for angle, flip in zip(angles_deg, flips, strict=True):
        inv = _rotation(float(angle)).T
        if flip:
            inv = inv * torch.tensor([-1.0, 1.0])
        thetas.append(torch.cat([inv, torch.zeros(2, 1)], dim=1))
    return torch.stack(thetas)


def _rotate_maps(x: torch.Tensor, theta: torch.Tensor, mode: str) -> torch.Tensor:
    """(B, C, h, w) maps turned about their centres; content from outside the frame is 0."""
    grid = F.affine_grid(theta.to(x.device), list(x.shape), align_corners=False)
    return F.grid_sample(x, grid.to(x.dtype), mode=mode, padding_mode="zeros", align_corners=False)


def rotate_labels(sample: dict, angle_deg: float, clamp_corners: bool = True) -> dict:
    """The labels turned like `rotate` turns the map.

    Corners are re-sorted to the canonical order of the rotated image (a turn can swap which corners
    are lowest), depths follow; with `clamp_corners` they are then clamped to the frame as the
    reference does (after the sort, so corners pushed onto one border keep their true order); the box
    becomes the axis-aligned hull of its turned corners, clamped.
    """
    out = dict(sample)
    corners = rotate_points(sample["corners_norm"], angle_deg)
    order = torch.as_tensor(canonical_order(corners.numpy()))
    out["corners_norm"] = corners[order].clamp(0.0, 1.0) if clamp_corners else corners[order]
    out["depth_virtual"] = sample["depth_virtual"][order]
    x1, y1, x2, y2 = sample["box_norm"].unbind(-1)
    box_pts = rotate_points(torch.stack([torch.stack([x1, y1]), torch.stack([x2, y1]),
                                         torch.stack([x1, y2]), torch.stack([x2, y2])]), angle_deg)
    out["box_norm"] = torch.cat([box_pts.min(0).values, box_pts.max(0).values]).clamp(0.0, 1.0)
    return out


def rotate(sample: dict, angle_deg: float) -> dict:
    """In-plane rotation of features, padding mask and labels in the same direction.

    Features: bilinear, zero fill. Mask: nearest, area turned in from outside the frame is padding.
    """
    out = rotate_labels(sample, angle_deg)
    theta = _theta([angle_deg], [False])
    out["features"] = _rotate_maps(sample["features"][None], theta, "bilinear")[0]
    valid = (~sample["padding_mask"]).to(torch.float32)[None, None]
    out["padding_mask"] = _rotate_maps(valid, theta, "nearest")[0, 0] < 0.5
    return out


def box_jitter(sample: dict, sigma: float, generator: torch.Generator) -> dict:
    """Independent noise on the 4 coordinates, clamped to the frame; x1 ≤ x2 and y1 ≤ y2 are kept."""
    out = dict(sample)
    b = (sample["box_norm"] + sigma * torch.randn(4, generator=generator)).clamp(0.0, 1.0)
    out["box_norm"] = torch.stack([torch.minimum(b[0], b[2]), torch.minimum(b[1], b[3]),
                                   torch.maximum(b[0], b[2]), torch.maximum(b[1], b[3])])
    return out


def neutral_params(sample: dict) -> dict:
    """`aug_*` fields of a training item that is not augmented (`apply_batch` only builds its mask)."""
    return {**sample, "aug_rotate": torch.tensor(False), "aug_angle": torch.tensor(0.0),
            "aug_flip": torch.tensor(False), "aug_noise_seed": torch.tensor(-1),
            "aug_noise_sigma": torch.tensor(0.0)}


class FeatureAugment:
    """The per-sample half of the training augmentation (labels + drawn parameters); `epoch`
    travels with each sample so workers always know it."""

    def __init__(self, cfg: AugConfig):
        self.cfg = cfg

    def __call__(self, sample: dict, epoch: int, generator: torch.Generator) -> dict:
        cfg = self.cfg
        sample = neutral_params(sample)
        if not cfg.enabled:
            return sample
        # Draw every random number unconditionally so one option does not shift another's stream.
        u = torch.rand(2, generator=generator)
        angle = float((2 * u[0] - 1) * cfg.rotation_deg)
        if cfg.rotation_deg > 0:
            sample = rotate_labels(sample, angle, cfg.clamp_corners)
            sample["aug_rotate"], sample["aug_angle"] = torch.tensor(True), torch.tensor(angle)
        if u[1] < cfg.flip_prob:
            sample = hflip_labels(sample)
            sample["aug_flip"] = torch.tensor(True)
        if epoch >= cfg.noise_start_epoch:
            # The noise itself is drawn in `apply_batch`, on the training device, from this seed.
            seed = int(torch.randint(0, 2 ** 62, (), generator=generator))
            if cfg.feature_noise_sigma > 0:
                sample["aug_noise_seed"] = torch.tensor(seed)
                sample["aug_noise_sigma"] = torch.tensor(float(cfg.feature_noise_sigma))
            if cfg.box_jitter_sigma > 0:
                sample = box_jitter(sample, cfg.box_jitter_sigma, generator)
        return sample


def frame_px(pad_box: torch.Tensor) -> int:
    """The letterbox side of a batch's rectangles (pad_left, pad_top, new_w, new_h): the longer image side
    fills the frame, so it is the largest new_w or new_h."""
    return int(pad_box[:, 2:].max())


def letterbox_masks(pad_box: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """(B, size, size) bool padding masks: the letterbox rectangles (pad_left, pad_top, new_w, new_h)
    sampled nearest-neighbour through `affine_grid` matrices θ (B, 2, 3), outside the frame padding.

    What `grid_sample(valid, affine_grid(θ), "nearest") < 0.5` gives for a 0/1 rectangle, without the
    size² grid: output pixel (j, i) reads the source pixel whose square holds its centre turned by θ
    about the frame centre, so it is valid iff that point p satisfies |p − rectangle centre| < half size
    on both axes (θ = identity gives exactly geometry.padding_masks). They can differ only for a centre
    landing exactly on a pixel edge, where grid_sample's round-half-to-even decides.
    """
    theta = theta.to(pad_box.device, torch.float32)
    size = frame_px(pad_box)
    c = (torch.arange(size, device=pad_box.device, dtype=torch.float32) + 0.5) - size / 2   # pixel centres
    box = pad_box.to(torch.float32)
    half = box[:, 2:] / 2                                            # (B, 2) half width, half height
    mid = box[:, :2] + half - size / 2                               # rectangle centre about the frame centre
    valid = None
    for axis in (0, 1):
        # source coordinate along `axis` of output pixel (row i, column j): θ[a,0]·c_j + θ[a,1]·c_i
        along_x = theta[:, axis, 0, None, None] * c[None, None, :] - mid[:, axis, None, None]
        along_y = theta[:, axis, 1, None, None] * c[None, :, None]
        inside = (along_x + along_y).abs_() < half[:, axis, None, None]
        valid = inside if valid is None else valid & inside
    return ~valid


def _noise(shape, seeds: list[int], sigmas: list[float], device: torch.device) -> torch.Tensor:
    """(B, *shape) N(0, sigmas[i]²), sample i from a generator of `device` seeded with seeds[i]."""
    out = torch.empty((len(seeds),) + tuple(shape), device=device)
    for i, (seed, sigma) in enumerate(zip(seeds, sigmas, strict=True)):
        out[i].normal_(0.0, sigma, generator=torch.Generator(device=device).manual_seed(seed))
    return out


def _augment(feats: torch.Tensor, pad_box: torch.Tensor, rotate: list[bool], flip: list[bool],
             angles: list[float], seeds: list[int], sigmas: list[float]) -> tuple[torch.Tensor, torch.Tensor]:
    """Float32 features turned/mirrored/noised and the padding masks of B samples, on feats' device."""
    device = feats.device
    feats = feats.float()
    theta = _theta([a if r else 0.0 for a, r in zip(angles, rotate, strict=True)], flip)   # the mirror folded into θ
    mask = letterbox_masks(pad_box, theta)
    r = [i for i, on in enumerate(rotate) if on]
    if r:
        # Features: rotation and mirror in one bilinear grid_sample.
        turned = _rotate_maps(feats[r], theta[r], "bilinear")
        feats = turned if len(r) == len(feats) else feats.index_copy(0, torch.tensor(r, device=device), turned)
    mirror_only = [i for i, (f, on) in enumerate(zip(flip, rotate, strict=True)) if f and not on]
    if mirror_only:
        idx = torch.tensor(mirror_only, device=device)
        feats = feats.index_copy(0, idx, feats[idx].flip(-1))
    n = [i for i, s in enumerate(seeds) if s >= 0 and sigmas[i] > 0]
    if n:
        z = _noise(feats.shape[1:], [seeds[i] for i in n], [sigmas[i] for i in n], device)
        if len(n) == len(feats):
            feats += z
        else:
            idx = torch.tensor(n, device=device)
            feats = feats.index_copy(0, idx, feats[idx] + z)
    return feats, mask


_CPU_POOL: ThreadPoolExecutor | None = None


def _augment_cpu(feats: torch.Tensor, pad_box: torch.Tensor, *params: list) -> tuple[torch.Tensor, torch.Tensor]:
    """`_augment` on a CPU, one sample per task over torch's intra-op thread count.

    Whole-batch passes over B feature maps run from main memory; one sample's map stays in cache
    through cast, turn and noise, and the per-sample generators run in parallel (torch releases
    the GIL). The results are the same as one `_augment` call over the batch.
    """
    global _CPU_POOL
    threads = torch.get_num_threads()
    if _CPU_POOL is None or _CPU_POOL._max_workers != threads:
        _CPU_POOL = ThreadPoolExecutor(threads, thread_name_prefix="moca3d-augment")
    B = len(feats)
    out = torch.empty(feats.shape, dtype=torch.float32)
    size = frame_px(pad_box)
    mask = torch.empty((B, size, size), dtype=torch.bool)

    def one(i: int) -> None:
        f, m = _augment(feats[i:i + 1], pad_box[i:i + 1], *(p[i:i + 1] for p in params))
        out[i], mask[i] = f[0], m[0]

    list(_CPU_POOL.map(one, range(B)))
    return out, mask


def apply_batch(batch: dict, device: torch.device | str | None = None) -> dict:
    """The batched half of the augmentation, after collate, on `device` (default: where the batch is).

    Training batches (with `aug_*` fields) get float32 features turned/mirrored/noised and their
    (B, 512, 512) padding masks; any other batch is only moved. Returns a new dict without the
    `aug_*` and `pad_box` fields.
    """
    device = torch.device(device) if device is not None else batch["features"].device
    b = {k: v.to(device, non_blocking=True) for k, v in batch.items() if k not in AUG_KEYS}
    if "aug_rotate" not in batch:
        return b
    params = (batch["aug_rotate"].bool().tolist(), batch["aug_flip"].bool().tolist(), batch["aug_angle"].tolist(),
              batch["aug_noise_seed"].tolist(), batch["aug_noise_sigma"].tolist())
    run = _augment_cpu if device.type == "cpu" and len(b["features"]) > 1 and torch.get_num_threads() > 1 else _augment
    b["features"], b["padding_mask"] = run(b["features"], b.pop("pad_box"), *params)
    return b


def augment_sample(aug: FeatureAugment, sample: dict, epoch: int, generator: torch.Generator) -> dict:
    """Both halves on one un-batched sample (features (C, h, w), `pad_box` (4,)): what a training
    batch holds for it after `apply_batch`."""
    s = aug(sample, epoch, generator)
    out = apply_batch({k: v[None] for k, v in s.items()})
    return {k: v[0] for k, v in out.items()}
