"""The ASGI application: routes, bearer auth, the request-size guard and the JSON error answers.

`create_app(predictor, cfg, ...)` serves one loaded `Predictor` (stages/serve.py loads it, in each
`--workers` process its own copy). Every error a client can cause is a 4xx (5xx for a
full queue or a timeout) with `{"error": "FIELD: what is wrong", "field": FIELD}`.
"""

from __future__ import annotations

import asyncio
import base64
import hmac
from contextlib import asynccontextmanager
from pathlib import Path

import cv2
import numpy as np
import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException
from starlette.requests import ClientDisconnect

from .. import __version__
from ..config.serve import ServeConfig
from ..draw import draw_results
from ..errors import MocaError
from ..predictor import Predictor
from ..results import box_results
from .batcher import Batcher, Busy
from .connections import quiet_emfile
from .guard import HostGuard
from .limits import (
    BadRequest,
    PixelBudget,
    check_inputs,
    decode_base64,
    decode_image,
    header_size,
    parse_boxes,
    parse_detections,
    parse_flag,
    parse_json,
    parse_K,
)

STATIC = Path(__file__).resolve().parent / "static"
FORM_FIELDS = ("image", "boxes", "K", "overlay")
JSON_FIELDS = ("image", "boxes", "detections", "K", "overlay")


def json_response(content, status: int = 200, headers: dict | None = None) -> Response:
    # orjson writes NaN (an invalid box's arrays) as null: the answer is always strict JSON.
    return Response(orjson.dumps(content), status, headers, media_type="application/json")


def error_response(status: int, message: str, field: str | None = None, headers: dict | None = None) -> Response:
    return json_response({"error": message, **({"field": field} if field else {})}, status, headers)


class BodyLimit:
    """ASGI middleware: a body over `limit` bytes is refused from Content-Length, or as it streams in."""

    def __init__(self, app, limit: int):
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and (not declared.isdigit() or int(declared) > self.limit):
            return await error_response(413, f"request: body of {declared.decode()[:20]} bytes is over the limit "
                                             f"of {self.limit} (serve.max_request_bytes)", "request")(
                scope, receive, send)
        seen = [0]

        async def limited():
            message = await receive()
            seen[0] += len(message.get("body", b""))
            if seen[0] > self.limit:
                raise BadRequest("request", f"body over the limit of {self.limit} bytes (serve.max_request_bytes)",
                                 413)
            return message

        return await self.app(scope, limited, send)


def result_json(r, meta: dict | None) -> dict:
    """One `BoxResult` as JSON in `predict`'s names, full float precision (the Predictor's numbers, bit for bit);
    `index`: the box's position among those sent."""
    return {"index": r.index, **(meta or {}), **r.to_dict(), "K_assumed": r.K_assumed}


def answer(item, dec: dict, meta: list | None, overlay: bool) -> dict:
    """The response body for one image: its camera, one entry per box kept (clipped ones flagged), how many
    lay wholly outside it, the overlay PNG if asked."""
    results = box_results(item.boxes, dec, item.K, item.K_assumed)
    body = {"width": item.photo.width, "height": item.photo.height, "K": item.K.tolist(),
            "K_assumed": item.K_assumed, "dropped_outside": results.dropped_outside,
            "results": [result_json(r, None if meta is None else meta[r.index]) for r in results]}
    if overlay:
        picture = draw_results(item.photo.rgb, results, scale=item.photo.scale)
        ok, png = cv2.imencode(".png", np.ascontiguousarray(picture[..., ::-1]))
        body["overlay_png"] = base64.b64encode(png.tobytes()).decode() if ok else None
    return body


async def read_request(request: Request, cfg: ServeConfig) -> tuple[bytes, object, list | None, object, bool]:
    """(image bytes, boxes array, detection fields or None, K or None, overlay) from a multipart form or JSON."""
    kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if kind == "application/json":
        body = parse_json(await request.body(), "request")
        if not isinstance(body, dict):
            raise BadRequest("request", "expected a JSON object {image, boxes | detections, K?, overlay?}")
        fields = body
        allowed = JSON_FIELDS
    elif kind == "multipart/form-data":
        fields = await request.form(max_files=1, max_fields=len(FORM_FIELDS) + 1,
                                    max_part_size=cfg.max_request_bytes)
        allowed = FORM_FIELDS
    else:
        raise BadRequest("request", f"content type '{kind}': send multipart/form-data (image file + boxes) or "
                                    "application/json (base64 image + boxes or detections)", 415)
    unknown = sorted(set(fields.keys()) - set(allowed))
    if unknown:
        raise BadRequest(unknown[0], f"unknown field; the fields are {', '.join(allowed)}")
    if "image" not in fields:
        raise BadRequest("image", "missing: attach the picture (a file field in a form, base64 in JSON)")
    image = fields["image"]
    data = decode_base64(image, "image") if kind == "application/json" else (
        await image.read() if hasattr(image, "read") else None)
    if data is None:
        raise BadRequest("image", "expected a file upload, got a text field")
    meta = None
    if "detections" in fields and "boxes" in fields:
        raise BadRequest("boxes", "give boxes or detections, not both")
    if "detections" in fields:
        boxes, meta = parse_detections(fields["detections"], cfg.max_boxes, cfg.min_score)
    elif "boxes" in fields:
        boxes = parse_boxes(fields["boxes"], cfg.max_boxes)
    else:
        raise BadRequest("boxes", "missing: a JSON list [[x1, y1, x2, y2], ...] in original pixels")
    return data, boxes, meta, parse_K(fields.get("K")), parse_flag(fields.get("overlay"), "overlay")


async def handle(request: Request, taken: list) -> Response:
    """Read, check and decode one request, queue it for the model thread, answer its JSON."""
    state = request.app.state
    data, boxes, meta, K, overlay = await read_request(request, state.cfg)
    width, height = header_size(data) if data else (0, 0)
    # A picture over serve.max_image_pixels is refused by decode_image before any pixel: it costs nothing.
    pixels = width * height if width * height <= state.cfg.max_image_pixels else 0
    await state.pixels.take(pixels)
    try:
        return await _answer(state, data, boxes, meta, K, overlay, taken)
    finally:
        await state.pixels.give(pixels)


async def _answer(state, data: bytes, boxes, meta, K, overlay: bool, taken: list) -> Response:
    def prepare():
        photo = decode_image(data, state.cfg.max_image_pixels)
        checked, K_checked = check_inputs(photo, boxes, K)
        return state.predictor.prepare(photo, checked, K_checked, name="image", warn=False,
                                       boxed=state.predictor.letterbox_photo(photo))

    item = await run_in_threadpool(prepare)
    dec = await asyncio.wrap_future(state.batcher.submit(item, taken))
    return json_response(await run_in_threadpool(answer, item, dec, meta, overlay))


async def predict(request: Request) -> Response:
    """POST /v1/predict: admitted into the bounded queue, answered within the timeout (upload included, so a
    client that stalls mid-upload gives its place back)."""
    cfg = request.app.state.cfg
    try:
        with request.app.state.batcher.admit() as taken:
            return await asyncio.wait_for(handle(request, taken), timeout=cfg.request_timeout_s)
    except Busy as exc:
        held = str(exc) or f"{cfg.max_queue} requests in hand (serve.max_queue)"
        return error_response(503, f"server busy: {held}; retry after {cfg.retry_after_s} s", None,
                              {"Retry-After": str(cfg.retry_after_s)})
    except TimeoutError:
        return error_response(504, f"request: not answered within {cfg.request_timeout_s:g} s "
                                   "(serve.request_timeout_s)", "request")
    except ClientDisconnect:
        return error_response(400, "request: the client went away mid-upload", "request")


PREDICT_DOC = {
    "requestBody": {"required": True, "content": {
        "multipart/form-data": {"schema": {"type": "object", "required": ["image", "boxes"], "properties": {
            "image": {"type": "string", "format": "binary", "description": "JPEG, PNG, WebP, ... (EXIF applied)"},
            "boxes": {"type": "string", "description": "JSON [[x1, y1, x2, y2], ...], original pixels"},
            "K": {"type": "string", "description": "optional JSON 3x3 intrinsics in pixels"},
            "overlay": {"type": "boolean", "description": "also answer overlay_png (base64 PNG)"}}}},
        "application/json": {"schema": {"type": "object", "required": ["image"], "properties": {
            "image": {"type": "string", "description": "base64 (or a data: URL) of the picture"},
            "boxes": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
            "detections": {"type": "array", "description": "COCO results [{bbox: [x, y, w, h], score, "
                                                           "category_id}] (instead of boxes)",
                           "items": {"type": "object"}},
            "K": {"type": "array"}, "overlay": {"type": "boolean"}}}}}},
    "responses": {"200": {"description": '{"width", "height", "K", "K_assumed", "results": [{"corners_px", '
                                         '"depths_m", "corners_cam_m", "cuboid", "cube"? (a MoCA3D-Cube model), '
                                         '"K_assumed", "valid", ...}], "overlay_png"?}'},
                  "4XX": {"description": '{"error": "FIELD: what is wrong", "field": "FIELD"}'},
                  "503": {"description": "queue full; Retry-After says when to come back"}},
}


def add_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(BadRequest)
    async def bad_request(_request, exc: BadRequest):
        return error_response(exc.status, str(exc), exc.field)

    @app.exception_handler(HTTPException)
    async def http_error(_request, exc: HTTPException):
        return error_response(exc.status_code, f"request: {exc.detail}", "request")

    @app.exception_handler(MocaError)
    async def user_error(_request, exc: MocaError):       # a check of the Predictor's that ours did not pre-empt
        return error_response(400, f"request: {exc}", "request")

    @app.exception_handler(Exception)
    async def internal(_request, exc: Exception):         # answered as JSON too; uvicorn logs the traceback
        return error_response(500, f"internal error: {type(exc).__name__}: {exc}", None)

    @app.exception_handler(RequestValidationError)
    async def invalid(_request, exc: RequestValidationError):
        return error_response(400, f"request: {exc.errors()[:1]}", "request")


class BearerAuth:
    """ASGI middleware: a bearer token guards /v1/ (the page, its files and /healthz stay open: they hold no data).

    Plain ASGI rather than Starlette's `BaseHTTPMiddleware`, which runs the app in a task group and so
    turns BodyLimit's 413 into an exception group (a 500)."""

    def __init__(self, app, token: str):
        self.app, self.expected = app, f"Bearer {token}".encode()

    async def __call__(self, scope, receive, send):
        if scope["type"] == "http" and scope["path"].startswith("/v1/"):
            given = dict(scope["headers"]).get(b"authorization", b"")
            if not hmac.compare_digest(given, self.expected):
                return await error_response(401, "Authorization: missing or wrong bearer token (header "
                                                 "'Authorization: Bearer TOKEN')", "Authorization",
                                            {"WWW-Authenticate": "Bearer"})(scope, receive, send)
        return await self.app(scope, receive, send)


def create_app(predictor: Predictor, cfg: ServeConfig, model_info: dict, token: str | None = None,
               allowed: frozenset[str] = frozenset(("127.0.0.1", "localhost", "::1"))) -> FastAPI:
    """`allowed`: the `Host` names served (serve/guard.py `allowed_hosts`)."""
    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.batcher = Batcher(predictor, cfg.max_batch_images, cfg.max_batch_boxes, cfg.batch_wait_ms / 1000.0,
                                    cfg.max_queue, cfg.model_threads)
        app.state.pixels = PixelBudget(cfg.max_decoded_pixels, cfg.request_timeout_s / 2)
        quiet_emfile(asyncio.get_running_loop())
        yield
        app.state.batcher.close()      # uvicorn has drained the requests in flight by now

    app = FastAPI(title="moca3d serve", version=__version__, lifespan=lifespan,
                  description="MoCA3D: 2D boxes in, 3D cuboids out. Contract: docs/serve.md.")
    app.state.predictor, app.state.cfg = predictor, cfg
    add_error_handlers(app)
    app.add_api_route("/v1/predict", predict, methods=["POST"], openapi_extra=PREDICT_DOC,
                      summary="Boxes of one image -> corners, depths and cuboids")
    app.add_api_route("/healthz", lambda: {"status": "ok"}, methods=["GET"], summary="200 once the model is loaded")
    app.add_api_route("/v1/model", lambda: model_info, methods=["GET"],
                      summary="Checkpoint and backbone ids and sha256, recipe, device, dtype, limits")
    app.add_api_route("/v1/stats", lambda: {"batches": app.state.batcher.batches,
                                            "images": app.state.batcher.images,
                                            "decoded_pixels_peak": app.state.pixels.peak},
                      methods=["GET"], summary="Backbone passes run and the images in them (the batching achieved)")
    app.add_api_route("/", lambda: FileResponse(STATIC / "index.html"), methods=["GET"], include_in_schema=False)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")
    app.add_middleware(BodyLimit, limit=cfg.max_request_bytes)
    if token is not None:
        app.add_middleware(BearerAuth, token=token)       # outside the body limit: a refused client sends no body
    app.add_middleware(HostGuard, allowed=allowed, token=token, respond=error_response)   # outermost
    return app
