"""`Predictor`: MoCA3D in-process — load the model and the backbone once, then images + 2D boxes -> 3D boxes.

    from moca3d_cli import Predictor
    predictor = Predictor.from_files("moca3d.safetensors", "facebook/dinov3-vitl16-pretrain-lvd1689m")
    for r in predictor("street.jpg", [[512, 300, 780, 470]]):
        print(r.corners_px, r.depths_m, r.cuboid.center_cam_m, r.K_assumed, r.to_dict())

The image is letterboxed exactly as `cache-features` does (data/images.py), so a model trained on
cached features sees the same pixels. The network's outputs are decoded by the post-processor that
validation and eval use (model/postprocess.py): its letterbox-frame corners un-letterboxed back to
original-image pixels, virtual depth (Z·H/f_y) made metric with K — the given one, or, without K, the
virtual camera the depth is defined for (f = 512 px at a 512 px image height, i.e. f = H for this
image, principal point at the image centre), flagged as assumed — and the unprojected corners
rectified to a cuboid (PCA vertex order + Kabsch). A MoCA3D-Cube checkpoint also gives its adapter's
own box (`BoxResult.cube`). A box whose network output is not finite comes back with `valid` False and
NaN arrays, never an exception. Nothing is written to disk.

What an image, its boxes and K may be is the input contract of inputs.py, shared with `predict` and
`serve`: a path is read as RGB (as displayed, EXIF applied), a PIL image as RGB; a numpy colour array
must say its order (`color="rgb"` or `"bgr"`, what `cv2.imread` gives); boxes past the image's edge
are clipped (flagged `clipped`), those wholly outside dropped and counted; no boxes, no results.
The boxes of all images of a backbone batch go through the head together, at most `head_boxes` per
pass (from the `head_memory_mb` budget), so the head's memory does not grow with the number of boxes.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch

from .budget import head_box_bytes, within_free_cores
from .console import log
from .data.images import Photo, ReadLimits, normalise_pixels, read_photo
from .devices import configure_threads, resolve_device
from .draw import draw_results
from .errors import MocaError
from .geometry import Letterbox, letterbox, letterbox_image, virtual_scale
from .geometry.camera import VIRTUAL_FOCAL_PX, VIRTUAL_HEIGHT_PX
from .geometry.letterbox import PAPER_FRAME_PX
from .inputs import Boxes, check_K, image_boxes, image_rgb8
from .model import MoCA3DCube, load_network
from .model.postprocess import output_shapes, postprocess
from .results import BoxResult, ImageResults, box_results

DEFAULT_BATCH_SIZE = 8        # images per backbone pass


def camera(K: np.ndarray | None, width: int, height: int) -> tuple[np.ndarray, bool]:
    """The given K, or the virtual camera scaled to this image (f = H, centred principal point)."""
    if K is not None:
        return K, False
    f = VIRTUAL_FOCAL_PX * height / VIRTUAL_HEIGHT_PX
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]]), True


@dataclass
class ImageInput:
    """One image ready for the network: its photo, its boxes after the input contract (inputs.py), camera
    and letterbox."""

    photo: Photo
    boxes: Boxes
    K: np.ndarray
    K_assumed: bool
    lb: Letterbox
    box_norm: np.ndarray
    small: np.ndarray             # (B,) boxes under the training filter's smallest area: expect a rough answer
    boxed: np.ndarray | None = None   # (size, size, 3) uint8 network letterbox, if made ahead (`letterbox_photo`)

    @property
    def boxes_px(self) -> np.ndarray:
        """(B, 4) the kept boxes, clipped to the image."""
        return self.boxes.boxes_px


def _per_box(items: Sequence[ImageInput]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each box's letterbox row (B, 4), image height (B,) and K (B, 3, 3), over all boxes of `items` in order."""
    counts = [len(it.boxes_px) for it in items]
    return (np.repeat(np.stack([it.lb.row for it in items]), counts, axis=0),
            np.repeat(np.array([float(it.lb.height) for it in items]), counts),
            np.repeat(np.stack([np.asarray(it.K, np.float64) for it in items]), counts, axis=0))


@lru_cache(maxsize=4)
def _input_table(family) -> np.ndarray:
    """(1, 256, 3) float32: each channel's 8-bit value -> network input, by `to_model_input`'s own arithmetic."""
    levels = torch.arange(256, dtype=torch.uint8).view(1, 256, 1).expand(3, 256, 1)
    return normalise_pixels(levels, family).permute(2, 1, 0).contiguous().numpy()


def normalise(boxed: Sequence[np.ndarray], family) -> torch.Tensor:
    """(size, size, 3) uint8 letterboxes -> (B, 3, size, size) float inputs: data/images.py `to_model_input`'s
    values (/255, then the backbone family's mean and std, in float32), element for element. Looked up from a
    256-entry table per channel: one pass over the pixels instead of four float passes (a quarter of the time)."""
    out = torch.empty((len(boxed), 3, *boxed[0].shape[:2]), dtype=torch.float32)
    planes = out.numpy()
    for i, image in enumerate(boxed):
        for c, plane in enumerate(cv2.split(cv2.LUT(image, _input_table(family)))):
            planes[i, c] = plane
    return out


def _recipe_predict() -> dict:
    """The paper recipe's `predict:` section: the Python API's defaults are the CLI's."""
    from .recipe_loader import read_recipe

    return read_recipe("omni3d_paper")[0]["predict"]


class Predictor:
    """The MoCA3D network and its frozen DINOv3, loaded once; call it on images and their 2D boxes.

    `limits`: what a picture may claim before it is decoded (file size, pixels; data/images.py; None:
    the recipe's predict.max_pixels and predict.max_file_mb);
    `head_memory_mb`: the head's working-memory budget, which sets how many boxes go through it at once;
    `threads`: torch's CPU threads, at most the cores other processes leave free (None: all of those, the
    CLI's choice)."""

    def __init__(self, model, backbone, device: torch.device, batch_size: int = DEFAULT_BATCH_SIZE,
                 checkpoint: Path | None = None, backbone_path: Path | None = None,
                 min_box_area_px: float | None = None, *, limits: ReadLimits | None = None,
                 head_memory_mb: float | None = None, threads: int | None = None):
        mc = model.config
        what_ckpt, what_bb = checkpoint or "the model", backbone_path or "the backbone"
        if backbone.embed_dim != mc.feature_channels:
            raise MocaError(f"{what_ckpt}: the model takes {mc.feature_channels}-channel features, the backbone "
                            f"{what_bb} gives {backbone.embed_dim}; use the backbone the model was trained with")
        if backbone.patch_size != mc.patch_size:
            raise MocaError(f"{what_ckpt}: the model expects patch size {mc.patch_size}, the backbone {what_bb} "
                            f"has {backbone.patch_size}")
        if batch_size < 1:
            raise MocaError(f"batch_size {batch_size}: must be at least 1 image per backbone pass")
        if head_memory_mb is not None and not head_memory_mb > 0:
            raise MocaError(f"head_memory_mb {head_memory_mb}: must be a positive number of MB")
        self.threads = configure_threads(within_free_cores(threads))
        self.model, self.backbone, self.device = model.eval(), backbone, device
        self.batch_size = batch_size
        self.checkpoint, self.backbone_path = checkpoint, backbone_path
        # the recipe's prepare.min_area_px: boxes smaller than training ever saw get a warning (None: no check)
        self.min_box_area_px = min_box_area_px
        recipe = _recipe_predict()
        if limits is None:
            limits = ReadLimits(int(recipe["max_pixels"]), int(float(recipe["max_file_mb"]) * 2 ** 20))
        self.limits = limits.check()
        # a path's longer side past this is decoded reduced (the CLI's predict.max_side_px)
        self.max_side_px = int(recipe["max_side_px"])
        budget = float(recipe["head_memory_mb"] if head_memory_mb is None else head_memory_mb)
        self.head_boxes = max(1, int(budget * 2 ** 20 // head_box_bytes(mc)))

    @classmethod
    def from_files(cls, checkpoint: str | Path, backbone: str | Path, device: str = "auto", dtype: str = "auto",
                   batch_size: int = DEFAULT_BATCH_SIZE, min_box_area_px: float | None = None,
                   model_overrides: dict | None = None, *, limits: ReadLimits | None = None,
                   head_memory_mb: float | None = None, threads: int | None = None) -> "Predictor":
        """Load a MoCA3D or MoCA3D-Cube checkpoint and its DINOv3 (paths, or Hugging Face Hub ids `ORG/NAME[:file]`).

        `model_overrides`: architecture a checkpoint without a recorded config cannot tell, e.g. {"nhead": 2}."""
        from .hub import resolve_backbone, resolve_checkpoint
        from .model.backbone import load_backbone

        # The checkpoint first: a missing model is the first error, before any backbone download.
        checkpoint = resolve_checkpoint(checkpoint)
        if not checkpoint.is_file():
            raise MocaError(f"{checkpoint}: checkpoint not found (a MoCA3D .safetensors or torch.save'd state dict)")
        backbone = resolve_backbone(backbone)
        threads = within_free_cores(threads)
        configure_threads(threads)         # before the first torch work, as the CLI does
        dev = resolve_device(device)
        model = load_network(checkpoint, **(model_overrides or {})).to(dev)
        net = load_backbone(backbone, dev, dtype)
        return cls(model, net, dev, batch_size, checkpoint, backbone, min_box_area_px, limits=limits,
                   head_memory_mb=head_memory_mb, threads=threads)

    @property
    def input_size(self) -> int:
        return self.model.config.input_size

    def photo(self, image, name: str, color: str | None = None, apply_exif: bool = True,
              max_side_px: int | None = None) -> Photo:
        """A path (read as displayed, RGB, within `limits`), a `Photo`, a PIL image, or an array in the order
        `color` names (inputs.py: the pixel types and ranges taken)."""
        if isinstance(image, Photo):
            return image
        if isinstance(image, (str, Path)):
            return read_photo(image, apply_exif, self.max_side_px if max_side_px is None else max_side_px,
                              self.limits)
        rgb = image_rgb8(image, name, color)
        return Photo(rgb, rgb.shape[1], rgb.shape[0])

    def letterbox_photo(self, photo: Photo) -> np.ndarray:
        """(size, size, 3) uint8: `photo` letterboxed for the network, as `cache-features` does. OpenCV's resize
        releases the GIL, so a reading or request thread can do it while the network runs."""
        return letterbox_image(photo.rgb, photo.letterbox_of_pixels(letterbox(photo.width, photo.height,
                                                                              self.input_size)))

    def prepare(self, image, boxes_xyxy, K=None, name: str | None = None, apply_exif: bool = True,
                max_side_px: int | None = None, warn: bool = True, color: str | None = None,
                boxed: np.ndarray | None = None) -> ImageInput:
        """Read and check one image's inputs by the input contract (inputs.py: boxes past the edge clipped,
        wholly outside dropped; a MocaError names what is wrong); no network pass.

        `warn`: log each box smaller than training ever saw (else only flag it in `ImageInput.small`);
        `boxed`: the image's `letterbox_photo`, if already made."""
        name = name or (str(image) if isinstance(image, (str, Path)) else "image")
        photo = self.photo(image, name, color, apply_exif, max_side_px)
        W, H = photo.width, photo.height
        boxes = image_boxes(boxes_xyxy, W, H, f"boxes of {name}")
        K_used, assumed = camera(None if K is None else check_K(K, W, H, f"K of {name}"), W, H)
        lb = letterbox(W, H, self.input_size)
        box_norm = lb.to_norm(boxes.boxes_px.reshape(-1, 2, 2)).reshape(-1, 4)
        # in the paper's 512 frame, as prepare's min_area_px rule measures whatever the model's input_size
        area = (box_norm[:, 2] - box_norm[:, 0]) * (box_norm[:, 3] - box_norm[:, 1]) * PAPER_FRAME_PX ** 2
        small = area < (self.min_box_area_px or 0.0)
        for i in np.flatnonzero(small) if warn else ():
            log(f"predict: {name} box {boxes.index[i]} covers less than {self.min_box_area_px:g} px² of the "
                f"{PAPER_FRAME_PX} letterbox; training saw no boxes that small, expect a rough answer")
        return ImageInput(photo, boxes, K_used, assumed, lb, box_norm, small, boxed)

    @property
    def cube(self) -> bool:
        """Whether the network is MoCA3D-Cube (its results carry the adapter's box)."""
        return isinstance(self.model, MoCA3DCube)

    def run(self, items: Sequence[ImageInput], heatmaps: bool = False) -> list[tuple[dict, np.ndarray | None]]:
        """One backbone pass over all `items` (at most `batch_size` of them), the head over all their boxes.

        -> per item the post-processor's dict (model/postprocess.py, cuboids included) and, with `heatmaps`,
        the (B, 8, h, w) heatmaps (else None). An item without boxes needs no pass: its dict holds empty arrays.
        """
        work = [it for it in items if len(it.boxes)]
        outputs, maps = self.heads(work, self.features(self.pixels(work)), heatmaps) if work else \
            ({k: np.empty((0, *shape), np.float32) for k, shape in output_shapes(self.cube).items()}, None)
        return self.decode(items, outputs, maps) if items else []

    def pixels(self, items: Sequence[ImageInput]) -> torch.Tensor:
        """(B, 3, size, size) letterboxed, normalised inputs, as `cache-features` makes them."""
        return normalise([self.letterbox_photo(it.photo) if it.boxed is None else it.boxed for it in items],
                         self.backbone.family)

    def features(self, pixels: torch.Tensor) -> torch.Tensor:
        """The frozen backbone's patch tokens, one pass for the whole batch."""
        with torch.inference_mode():
            return self.backbone.features(pixels.to(self.device)).float()

    def heads(self, items: Sequence[ImageInput], feats: torch.Tensor, heatmaps: bool = False):
        """The network over every box of every item, `head_boxes` boxes per pass -> (its outputs that the
        post-processor reads, each over all boxes in item order; heatmaps or None)."""
        dev = self.device
        counts = torch.tensor([len(it.boxes_px) for it in items], device=dev)
        owner = torch.repeat_interleave(torch.arange(len(items), device=dev), counts)
        masks = torch.from_numpy(np.stack([it.lb.padding_mask() for it in items])).to(dev)
        box_norm = torch.as_tensor(np.concatenate([it.box_norm for it in items]), dtype=torch.float32, device=dev)
        camera = self._cube_inputs(items) if self.cube else {}
        n = len(owner)
        # Filled in place: a small array kept per chunk would pin the heap between the chunks' large maps
        # (glibc's dynamic mmap threshold) and let the process grow with the box count after all.
        outputs = {k: np.empty((n, *shape), np.float32) for k, shape in output_shapes(self.cube).items()}
        maps = None
        with torch.inference_mode():
            context = self.model.image_context(feats, masks)     # once per image, not per box
            for start in range(0, n, self.head_boxes):
                sl = slice(start, start + self.head_boxes)
                out = self.model.boxes(context, box_norm[sl], owner[sl], depth_maps=False,
                                       **{k: v[sl] for k, v in camera.items()})
                for key, values in outputs.items():
                    values[sl] = out[key].float().cpu().numpy()
                if heatmaps and "heatmaps" in out:
                    if maps is None:
                        maps = np.empty((n, *out["heatmaps"].shape[1:]), np.float32)
                    maps[sl] = out["heatmaps"].float().cpu().numpy()
                del out
        return outputs, maps

    def _cube_inputs(self, items: Sequence[ImageInput]) -> dict[str, torch.Tensor]:
        """MoCA3D-Cube's inputs per box, as eval's dataset items hold them (float32): K, the letterbox row and
        virtual depth per metre H / f_y."""
        rows, height, K = _per_box(items)
        as_tensor = lambda a: torch.as_tensor(a, dtype=torch.float32, device=self.device)  # noqa: E731
        return {"K": as_tensor(K), "letterbox": as_tensor(rows),
                "virtual_per_m": as_tensor(virtual_scale(height, K[:, 1, 1]).astype(np.float32))}

    def decode(self, items: Sequence[ImageInput], outputs: dict, maps: np.ndarray | None = None
               ) -> list[tuple[dict, np.ndarray | None]]:
        """The heads' outputs for all boxes of `items` through the post-processor, split per item."""
        dec = postprocess(outputs, *_per_box(items))
        out, start = [], 0
        for it in items:
            sl = slice(start, start + len(it.boxes_px))
            start = sl.stop
            out.append(({k: v[sl] for k, v in dec.items()}, None if maps is None else maps[sl]))
        return out

    def __call__(self, image, boxes_xyxy, K=None, *, color: str | None = None) -> ImageResults:
        """One image and its (N, 4) boxes -> one result per box (none for N = 0). `image`: a path (read as
        RGB, EXIF applied), a PIL image, or an array (gray, RGB/BGR, RGBA/BGRA; uint8, uint16 or float in
        [0, 1]); a colour array needs `color`. A box past the image's edge is clipped (`clipped`), one
        wholly outside has no result (counted in the list's `dropped_outside`; `index` says which box each is)."""
        return self.batch([image], [boxes_xyxy], None if K is None else [K], color=color)[0]

    def batch(self, images: Sequence, boxes_list: Sequence, Ks: Sequence | None = None, *,
              color: str | None = None) -> list[ImageResults]:
        """Several images at once, `batch_size` per backbone pass, all their boxes through the head
        together (`head_boxes` per pass) -> per image, one result per box (an image without boxes: none)."""
        if len(boxes_list) != len(images) or (Ks is not None and len(Ks) != len(images)):
            raise MocaError(f"Predictor.batch: {len(images)} images, {len(boxes_list)} box arrays"
                            + ("" if Ks is None else f", {len(Ks)} K") + " (one per image needed)")
        results = []
        for start in range(0, len(images), self.batch_size):
            # Read a batch at a time: only `batch_size` full-size pictures are held at once.
            chunk = [self.prepare(images[i], boxes_list[i], None if Ks is None else Ks[i],
                                  name=None if isinstance(images[i], (str, Path)) else f"image {i}", color=color)
                     for i in range(start, min(start + self.batch_size, len(images)))]
            for it, (dec, _) in zip(chunk, self.run(chunk), strict=True):
                results.append(box_results(it.boxes, dec, it.K, it.K_assumed))
        return results

    def draw(self, image, results: Sequence[BoxResult], *, color: str | None = None,
             labels: Sequence[str] | None = None, free_corners: bool = False) -> np.ndarray:
        """`image` with each box, its rectified cuboid (near face solid) and a label (default `#i`), in the
        same colour order as given (an array in `color` order comes back in that order; a path: RGB).
        `free_corners`: also the network's 8 free corners with their canonical indices."""
        photo = self.photo(image, "image", color)
        out = draw_results(photo.rgb, results, labels, photo.scale, free_corners)
        return np.ascontiguousarray(out[..., ::-1]) if color == "bgr" else out
