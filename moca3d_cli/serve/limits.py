"""What one request may ask of the server, and the checks that turn a bad request into a 4xx naming its field.

Everything a client sends is bytes or JSON: an image is decoded from the upload (never from a path the
client names), after its header has told its size, so a picture declaring 40000 x 40000 pixels is
refused before any pixel is allocated. Boxes and intrinsics get the Predictor's own checks, with the
request field named in the message.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import io
import math

import cv2
import numpy as np

from ..bounded import JSONError, loads_json, short
from ..data import images
from ..data.images import Photo
from ..errors import MocaError
from ..inputs import check_K, image_boxes
from .batcher import Busy

# A string field of a detection echoed back in the answer (an id, a category name).
MAX_ECHO_CHARS = 256


class BadRequest(Exception):
    """A client's mistake: answered `status` with `{"error": message, "field": field}`."""

    def __init__(self, field: str, message: str, status: int = 400):
        super().__init__(f"{field}: {message}")
        self.field, self.status = field, status


def header_size(data: bytes, field: str = "image") -> tuple[int, int]:
    """(width, height) from the image header alone: `predict`'s own header read, on the upload's bytes."""
    size = images.header_size(io.BytesIO(data))
    if size is None:
        raise BadRequest(field, "not an image in a known format (JPEG, PNG, WebP, BMP, TIFF, ...)", 415)
    return size[0], size[1]


def decode_image(data: bytes, max_pixels: int, field: str = "image") -> Photo:
    """The picture as displayed (EXIF orientation applied, any mode -> 8-bit RGB), as `predict` reads files."""
    if not data:
        raise BadRequest(field, "empty file")
    width, height = header_size(data, field)
    if width * height > max_pixels:
        raise BadRequest(field, f"{width}x{height} = {width * height} pixels is over the limit of {max_pixels} "
                                f"(serve.max_image_pixels); send a smaller picture", 413)
    # IMREAD_COLOR: the decoder and flags of data/images.py read_photo, so an upload gives predict's pixels.
    image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise BadRequest(field, "not a decodable image (corrupt or unsupported format)", 415)
    cv2.cvtColor(image, cv2.COLOR_BGR2RGB, dst=image)
    return Photo(image, image.shape[1], image.shape[0])


def decode_base64(text, field: str) -> bytes:
    if not isinstance(text, str):
        raise BadRequest(field, "expected a base64 string")
    if text.startswith("data:") and "," in text:      # a data URL, as browsers make them
        text = text.split(",", 1)[1]
    try:
        return base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        raise BadRequest(field, "not valid base64") from None


def parse_json(text, field: str):
    """A JSON form field or body (or a value already parsed from a JSON body), through the CLI's one bounded
    reader: nesting past MAX_DEPTH, NaN/Infinity and numbers past a float's range are a 400, not a 500."""
    if not isinstance(text, (str, bytes)):
        return text
    try:
        return loads_json(text, allow_nan=False)
    except JSONError as exc:
        raise BadRequest(field, f"not valid JSON ({exc.msg}{exc.where})") from None


def echoed(value, field: str):
    """A detection's id / category_id / image_id / score, echoed in the answer: a number, a string or null
    of bounded size (a 300-deep list or a 10**400 would break the answer's JSON writer)."""
    if value is None or isinstance(value, bool):
        return value
    if isinstance(value, int) and -(1 << 63) <= value < (1 << 64):
        return value
    if isinstance(value, float) and math.isfinite(value):
        return value
    if isinstance(value, str) and len(value) <= MAX_ECHO_CHARS:
        return value
    raise BadRequest(field, f"expected a number or a string of at most {MAX_ECHO_CHARS} characters, "
                            f"got {short(value, 40)}")


def parse_boxes(value, max_boxes: int, field: str = "boxes") -> np.ndarray:
    """[[x1, y1, x2, y2], ...] finite numbers in original pixels -> (N, 4); the image bounds come later."""
    value = parse_json(value, field)
    if not isinstance(value, list):         # [] is a picture without boxes: answered with no results
        raise BadRequest(field, "expected a JSON list of boxes [[x1, y1, x2, y2], ...]")
    if len(value) > max_boxes:
        raise BadRequest(field, f"{len(value)} boxes, over the limit of {max_boxes} (serve.max_boxes)", 413)
    for i, box in enumerate(value):
        if (not isinstance(box, list) or len(box) != 4
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                           for v in box)):
            raise BadRequest(field, f"box {i}: expected 4 finite numbers x1, y1, x2, y2, got {short(box, 80)}")
    return np.asarray(value, dtype=np.float64)


def parse_detections(value, max_boxes: int, min_score: float, field: str = "detections") -> tuple[np.ndarray, list]:
    """COCO results [{"bbox": [x, y, w, h], "score", "category_id", ...}] -> (N, 4) x1,y1,x2,y2 and their
    fields (echoed in the answer), those under `min_score` dropped."""
    if not isinstance(value, list):
        raise BadRequest(field, 'expected a list of COCO detections [{"bbox": [x, y, w, h], ...}]')
    if len(value) > max_boxes:
        raise BadRequest(field, f"{len(value)} detections, over the limit of {max_boxes} (serve.max_boxes)", 413)
    boxes, meta = [], []
    for i, det in enumerate(value):
        if not isinstance(det, dict) or "bbox" not in det:
            raise BadRequest(field, f"detection {i}: expected an object with 'bbox': [x, y, w, h]")
        [(x, y, w, h)] = parse_boxes([det["bbox"]], 1, f"{field}[{i}].bbox")
        score = det.get("score")
        if score is not None and (isinstance(score, bool) or not isinstance(score, (int, float))
                                  or not math.isfinite(score)):
            raise BadRequest(f"{field}[{i}].score", f"expected a finite number, got {short(score, 40)}")
        if score is not None and score < min_score:
            continue
        boxes.append([x, y, x + w, y + h])
        meta.append({"detection": i, **{k: echoed(det[k], f"{field}[{i}].{k}")
                                        for k in ("score", "category_id", "image_id", "id") if k in det}})
    return np.asarray(boxes, dtype=np.float64).reshape(-1, 4), meta


def parse_K(value, field: str = "K") -> np.ndarray | None:
    """Optional 3x3 intrinsics in pixels; the plausibility check needs the image size (`check_inputs`)."""
    if value is None or value == "":
        return None
    value = parse_json(value, field)
    try:
        K = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise BadRequest(field, "expected a 3x3 list of numbers [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]") from None
    if K.shape != (3, 3):
        raise BadRequest(field, f"expected a 3x3 matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got shape {K.shape}")
    return K


def check_inputs(photo: Photo, boxes: np.ndarray, K: np.ndarray | None, box_field: str = "boxes"
                 ) -> tuple[np.ndarray, np.ndarray | None]:
    """The input contract's box and intrinsics checks (inputs.py) against this image, their message under the
    request's field; the boxes come back as sent (the Predictor clips them, flagging each)."""
    try:
        image_boxes(boxes, photo.width, photo.height, box_field)
    except MocaError as exc:
        raise BadRequest(box_field, str(exc).removeprefix(f"{box_field}: ")) from None
    try:
        K = None if K is None else check_K(K, photo.width, photo.height, "K")
    except MocaError as exc:
        raise BadRequest("K", str(exc).removeprefix("K: ")) from None
    return boxes, K


def parse_flag(value, field: str) -> bool:
    if isinstance(value, bool):
        return value
    text = str(value).strip().lower() if value is not None else ""
    if text in ("", "0", "false", "no", "off"):
        return False
    if text in ("1", "true", "yes", "on"):
        return True
    raise BadRequest(field, f"expected true or false, got {text[:40]!r}")


class PixelsBusy(Busy):
    """The decoded-pixel budget stayed full for the wait allowed: a 503 like a full queue."""


class PixelBudget:
    """The decoded pixels the whole worker may hold at once (`serve.max_decoded_pixels`): an 8000x5000 PNG of
    39 KB costs 120 MB decoded, so `max_queue` of them could take gigabytes. A request takes its image's
    pixels (from the header) before decoding and gives them back once answered; past the budget it waits,
    and after `wait_s` it is a 503 (`Busy`) without having decoded anything."""

    def __init__(self, total_pixels: int, wait_s: float):
        self.total, self.wait_s, self.used, self.peak = int(total_pixels), float(wait_s), 0, 0
        self._cond = asyncio.Condition()

    async def take(self, pixels: int) -> None:
        async with self._cond:
            try:
                await asyncio.wait_for(self._cond.wait_for(lambda: self.used + pixels <= self.total), self.wait_s)
            except TimeoutError:
                raise PixelsBusy(f"{self.used} decoded pixels in hand, the budget is {self.total} "
                           f"(serve.max_decoded_pixels)") from None
            self.used += pixels
            self.peak = max(self.peak, self.used)

    async def give(self, pixels: int) -> None:
        async with self._cond:
            self.used -= pixels
            self._cond.notify_all()
