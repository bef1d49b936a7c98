"""`moca3d serve` as a real server process on a loopback port: the Predictor's numbers over HTTP, every bad
request a 4xx naming its field (and the server still serving), the bounded queue, 8 concurrent clients,
--host exposure checks, --workers, and SIGTERM draining a request in flight.

One server per module (bearer token on, small limits); the SIGTERM test ends it and so runs last.
"""

import base64
import http.client
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from recipes import model_config

from moca3d_cli.cli import main
from moca3d_cli.model import build_model, save_checkpoint
from moca3d_cli.model.backbone import resolve_dtype
from moca3d_cli.model.random_backbone import make_random_original_checkpoint
from moca3d_cli.predictor import Predictor
from moca3d_cli.serve.client import Client, multipart

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "test-secret"
MAX_QUEUE = 8
LIMITS = [f"serve.max_queue={MAX_QUEUE}", "serve.max_boxes=5", "serve.max_image_pixels=1000000",
          "serve.max_request_bytes=300000", "serve.batch_wait_ms=20", "serve.request_timeout_s=20",
          "serve.retry_after_s=2", "serve.model_threads=2"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tiny_model(root: Path) -> tuple[Path, Path]:
    """A random MoCA3D checkpoint and DINOv3 backbone in their real on-disk formats."""
    cfg = model_config(feature_channels=32, d_model=32, nhead=2, encoder_layers=1, decoder_layers=1,
                       dim_feedforward=64)
    torch.manual_seed(0)
    ckpt = save_checkpoint(root / "tiny.safetensors", build_model(cfg).eval(), cfg)
    return ckpt, make_random_original_checkpoint(root / "backbone.pth", embed_dim=32, depth=1, num_heads=2)


class Server:
    """`moca3d serve` in a child process, on a free loopback port, up once /healthz answers 200."""

    def __init__(self, ckpt: Path, backbone: Path, *args: str, log: Path):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = log
        cmd = [sys.executable, "-m", "moca3d_cli.cli", "serve", "--checkpoint", str(ckpt), "--backbone",
               str(backbone), "--port", str(self.port), "--threads", "1", *args]
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        env.pop("MOCA3D_SERVE_TOKEN", None)
        with open(log, "wb") as out:
            self.proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, env=env)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, f"server exited {self.proc.returncode}: {log.read_text()[-2000:]}"
            try:
                if Client(self.url, timeout_s=2).request("GET", "/healthz")[0] == 200:
                    return
            except OSError:
                pass
            time.sleep(0.2)
        self.stop()
        raise AssertionError(f"server not up within 120 s: {log.read_text()[-2000:]}")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("serve")
    ckpt, backbone = tiny_model(root)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    ok, png = cv2.imencode(".png", rgb[..., ::-1])
    return {"root": root, "ckpt": ckpt, "backbone": backbone, "rgb": rgb, "png": png.tobytes()}


@pytest.fixture(scope="module")
def server(files):
    srv = Server(files["ckpt"], files["backbone"], "--token", TOKEN, *LIMITS, log=files["root"] / "server.log")
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def predictor(files, one_thread):
    return Predictor.from_files(files["ckpt"], files["backbone"], device="cpu")


def client(server) -> Client:
    return Client(server.url, token=TOKEN, timeout_s=60)


def png_header(width: int, height: int) -> bytes:
    """A PNG that declares width x height in a well-formed IHDR and holds almost no data: only a reader that
    decodes before checking the size would allocate it."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + \
        chunk(b"IEND", b"")


def assert_same(answer: dict, expected, rtol=1e-5) -> None:
    """The Predictor's numbers. The rectified cuboid is compared by its centre only (not its size, turn or
    vertex order): the random tiny model puts all 8 corners within a millimetre, so the cuboid's shape
    amplifies the float rounding of another head batch (the server gathers requests; the Predictor here
    runs one) far past `rtol`."""
    assert len(answer["results"]) == len(expected)
    for got, want in zip(answer["results"], expected, strict=True):
        assert got["valid"] == want.valid and got["K_assumed"] == want.K_assumed
        for key, value in (("corners_px", want.corners_px), ("depths_m", want.depths_m),
                           ("corners_cam_m", want.corners_cam_m), ("box_px", want.box_px)):
            np.testing.assert_allclose(got[key], value, rtol=rtol, atol=1e-6, err_msg=key)
        np.testing.assert_allclose(got["cuboid"]["center_cam_m"], want.cuboid.center_cam_m, rtol=rtol, atol=1e-6)


def test_health_model_and_the_predictors_numbers(server, files, predictor):
    c = client(server)
    status, info = c.json("GET", "/v1/model")
    assert status == 200
    assert info["checkpoint"]["file"] == "tiny.safetensors" and len(info["checkpoint"]["sha256"]) == 64
    # dtype auto: bf16 on a CPU with native bf16 (AVX512-BF16, AMX), else fp32
    auto = str(resolve_dtype("auto", torch.device("cpu"))).removeprefix("torch.")
    assert len(info["backbone"]["sha256"]) == 64 and info["device"] == "cpu" and info["dtype"] == auto
    assert info["serve_recipe"] == "omni3d_paper" and info["limits"]["max_boxes"] == 5
    assert "recipe" not in info      # it named the serve settings' recipe, read as the model's (the demo's too)
    status, schema = c.json("GET", "/openapi.json")
    assert status == 200 and "multipart/form-data" in schema["paths"]["/v1/predict"]["post"]["requestBody"]["content"]
    boxes = [[10, 20, 80, 100], [90, 10, 150, 60]]
    K = [[150.0, 0, 82], [0, 140.0, 58], [0, 0, 1]]
    status, body = c.predict(files["png"], boxes, overlay=True)
    assert status == 200, body
    assert_same(body, predictor(files["rgb"], boxes, color="rgb"))
    assert body["K_assumed"] and body["width"] == 160 and body["height"] == 120
    overlay = cv2.imdecode(np.frombuffer(base64.b64decode(body["overlay_png"]), np.uint8), cv2.IMREAD_COLOR)
    assert overlay.shape == (120, 160, 3) and not np.array_equal(overlay[..., ::-1], files["rgb"])
    status, body = c.predict(files["png"], boxes[:1], K=K)
    assert status == 200 and not body["K_assumed"]
    assert_same(body, predictor(files["rgb"], boxes[:1], K, color="rgb"))
    # The JSON variant: a base64 image and a detector's COCO results, their fields echoed.
    dets = [{"bbox": [10, 20, 70, 80], "score": 0.9, "category_id": 3}, {"bbox": [90, 10, 60, 50], "score": 0.1}]
    status, body = c.json("POST", "/v1/predict", {"image": base64.b64encode(files["png"]).decode(),
                                                  "detections": dets, "K": K})
    assert status == 200, body
    assert_same(body, predictor(files["rgb"], boxes, K, color="rgb"))
    assert body["results"][0]["score"] == 0.9 and body["results"][0]["category_id"] == 3
    assert body["results"][1]["detection"] == 1


def test_the_input_contract_clipping_dropping_and_no_boxes_as_the_predictor(server, files, predictor):
    """Past the edge: clipped and flagged, as the API and predict do; wholly outside: dropped and counted;
    no boxes or detections: an empty answer, not a 400."""
    c = client(server)
    boxes = [[-1, 20, 161, 100], [170, 10, 200, 50], [10, 20, 80, 100]]
    status, body = c.predict(files["png"], boxes)
    assert status == 200, body
    expected = predictor(files["rgb"], boxes, color="rgb")
    assert_same(body, expected)
    assert [r["index"] for r in body["results"]] == [0, 2] and body["dropped_outside"] == 1
    assert [r["clipped"] for r in body["results"]] == [True, False]
    png64 = base64.b64encode(files["png"]).decode()
    for payload in ({"image": png64, "boxes": []}, {"image": png64, "detections": []}):
        status, body = c.json("POST", "/v1/predict", payload)
        assert status == 200 and body["results"] == [] and body["dropped_outside"] == 0, (payload, body)
    status, body = c.predict(files["png"], [])
    assert status == 200 and body["results"] == []


def test_exif_orientation_applied_as_predict_does(server, files, predictor, tmp_path):
    from PIL import Image

    # The stored pixels are the upright picture turned; EXIF orientation 6 says "turn 90° clockwise to view".
    stored = np.ascontiguousarray(np.rot90(files["rgb"], 1))          # 160 x 120 stored, 120 x 160 shown
    exif = Image.Exif()
    exif[0x0112] = 6
    path = tmp_path / "turned.jpg"
    Image.fromarray(stored).save(path, quality=95, exif=exif)
    from moca3d_cli.data.images import read_photo

    shown = read_photo(path)
    assert (shown.width, shown.height) == (160, 120)
    status, body = client(server).predict(path.read_bytes(), [[10, 20, 80, 100]], filename="turned.jpg")
    assert status == 200, body
    assert (body["width"], body["height"]) == (160, 120)
    assert_same(body, predictor(shown.rgb, [[10, 20, 80, 100]], color="rgb"))


def bad_cases(files) -> list:
    """(what, request kwargs for Client.request, status, field)."""
    png = files["png"]

    def form(fields, image=png, name="image"):
        body, kind = multipart(fields, {} if image is None else {name: ("x.png", image)})
        return {"method": "POST", "path": "/v1/predict", "body": body, "content_type": kind}

    def body_json(payload):
        return {"method": "POST", "path": "/v1/predict", "body": json.dumps(payload).encode(),
                "content_type": "application/json"}

    ok = '[[10, 20, 80, 100]]'
    return [
        ("no image", form({"boxes": ok}, image=None), 400, "image"),
        ("no boxes", form({}), 400, "boxes"),
        ("boxes not JSON", form({"boxes": "[[1,2"}), 400, "boxes"),
        ("box of 3 numbers", form({"boxes": "[[10, 20, 80]]"}), 400, "boxes"),
        ("empty box", form({"boxes": "[[80, 20, 10, 100]]"}), 400, "boxes"),
        ("too many boxes", form({"boxes": json.dumps([[10, 20, 80, 100]] * 6)}), 413, "boxes"),
        ("K not 3x3", form({"boxes": ok, "K": "[[1, 0], [0, 1]]"}), 400, "K"),
        ("K not a camera", form({"boxes": ok, "K": "[[1e9, 0, 80], [0, 1e9, 60], [0, 0, 1]]"}), 400, "K"),
        ("overlay not a flag", form({"boxes": ok, "overlay": "perhaps"}), 400, "overlay"),
        ("unknown field", form({"boxes": ok, "path": "/etc/passwd"}), 400, "path"),
        ("image not an image", form({"boxes": ok}, image=b"GIF-ish nonsense" * 10), 415, "image"),
        ("empty image", form({"boxes": ok}, image=b""), 400, "image"),
        ("PNG declaring 40000x40000", form({"boxes": ok}, image=png_header(40000, 40000)), 413, "image"),
        ("PNG declaring 2000x2000", form({"boxes": ok}, image=png_header(2000, 2000)), 413, "image"),
        ("truncated PNG", form({"boxes": ok}, image=png[:200]), 415, "image"),
        ("image as text", {**form({"boxes": ok, "image": "abc"}, image=None)}, 400, "image"),
        ("body over the limit", form({"boxes": ok}, image=b"\0" * 400_000), 413, "request"),
        ("form urlencoded", {"method": "POST", "path": "/v1/predict", "body": b"boxes=1",
                             "content_type": "application/x-www-form-urlencoded"}, 415, "request"),
        ("JSON not an object", body_json([1, 2]), 400, "request"),
        ("JSON broken", {**body_json({}), "body": b"{"}, 400, "request"),
        ("JSON bad base64", body_json({"image": "***", "boxes": [[1, 1, 5, 5]]}), 400, "image"),
        ("JSON path as image", body_json({"image": "/etc/passwd", "boxes": [[1, 1, 5, 5]]}), 400, "image"),
        ("detections without bbox", body_json({"image": base64.b64encode(png).decode(),
                                               "detections": [{"score": 1}]}), 400, "detections"),
        ("detection bbox of 2", body_json({"image": base64.b64encode(png).decode(),
                                           "detections": [{"bbox": [1, 2]}]}), 400, "detections[0].bbox"),
        ("boxes and detections", body_json({"image": base64.b64encode(png).decode(), "boxes": [[1, 1, 5, 5]],
                                            "detections": [{"bbox": [1, 1, 4, 4]}]}), 400, "boxes"),
        ("unknown path", {"method": "GET", "path": "/v1/nothing"}, 404, "request"),
        ("wrong method", {"method": "GET", "path": "/v1/predict"}, 405, "request"),
    ]


def test_every_bad_request_is_a_4xx_naming_its_field_and_the_server_keeps_serving(server, files):
    c = client(server)
    for what, request, status, field in bad_cases(files):
        t0 = time.monotonic()
        got, headers, raw = c.request(**request)
        body = json.loads(raw)
        assert got == status, (what, got, body)
        assert body.get("field") == field and body["error"].startswith(field), (what, body)
        assert time.monotonic() - t0 < 10, f"{what}: slow (decoded?)"
    # A chunked body declares no length: it is counted as it streams in.
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
    body, kind = multipart({"boxes": "[[10, 20, 80, 100]]"}, {"image": ("x.png", b"\0" * 400_000)})
    conn.request("POST", "/v1/predict", body=(body[i:i + 65536] for i in range(0, len(body), 65536)),
                 headers={"Content-Type": kind, "Authorization": f"Bearer {TOKEN}"}, encode_chunked=True)
    response = conn.getresponse()
    assert response.status == 413 and json.loads(response.read())["field"] == "request"
    conn.close()
    # No bearer token, or a wrong one: 401; the page and /healthz stay open.
    for token in (None, "wrong"):
        status, headers, raw = Client(server.url, token=token).request("GET", "/v1/model")
        assert status == 401 and json.loads(raw)["field"] == "Authorization" and headers["www-authenticate"]
    assert Client(server.url).request("GET", "/")[0] == 200
    assert b"Predict" in Client(server.url).request("GET", "/")[2]
    assert Client(server.url).request("GET", "/static/app.js")[0] == 200
    status, body = c.predict(files["png"], [[10, 20, 80, 100]])
    assert status == 200 and body["results"][0]["valid"]
    assert server.proc.poll() is None


def stalled_upload(server) -> socket.socket:
    """A request whose body never finishes arriving: it holds its place in the queue until it times out."""
    s = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    s.sendall(f"POST /v1/predict HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {TOKEN}\r\nContent-Type: "
              f"multipart/form-data; boundary=b\r\nContent-Length: 5000\r\n\r\n--b\r\n".encode())
    return s


def test_a_full_queue_answers_503_with_retry_after(server, files):
    stalled = [stalled_upload(server) for _ in range(MAX_QUEUE)]
    try:
        c = client(server)
        deadline = time.monotonic() + 15   # until every stalled request has been admitted
        while True:
            status, headers, raw = c.request("POST", "/v1/predict", *multipart(
                {"boxes": "[[10, 20, 80, 100]]"}, {"image": ("x.png", files["png"])}))
            if status == 503 or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert status == 503, raw
        assert headers["retry-after"] == "2" and "serve.max_queue" in json.loads(raw)["error"]
    finally:
        for s in stalled:
            s.close()
    deadline = time.monotonic() + 15
    status = None
    while status != 200 and time.monotonic() < deadline:
        status, _ = c.predict(files["png"], [[10, 20, 80, 100]])
        time.sleep(0.05)
    assert status == 200


def test_eight_concurrent_clients_are_batched_and_get_their_own_answers(server, files, predictor):
    rng = np.random.default_rng(1)
    jobs = []
    for k in range(16):
        rgb = rng.integers(0, 255, (96 + 8 * k, 128, 3), dtype=np.uint8)
        box = [5 + k, 6, 60 + 2 * k, 80]
        jobs.append((rgb, cv2.imencode(".png", rgb[..., ::-1])[1].tobytes(), box))
    answers: dict = {}
    _, before = client(server).json("GET", "/v1/stats")

    def worker(idx: int):
        c = client(server)
        for j in range(idx, len(jobs), 8):
            answers[j] = c.predict(jobs[j][1], [jobs[j][2]])

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert sorted(answers) == list(range(16))
    for j, (status, body) in answers.items():
        assert status == 200, body
        assert_same(body, predictor(jobs[j][0], [jobs[j][2]], color="rgb"), rtol=1e-4)
    _, after = client(server).json("GET", "/v1/stats")
    images, batches = after["images"] - before["images"], after["batches"] - before["batches"]
    assert images == 16 and batches < images, (images, batches)    # some requests shared a backbone pass


def test_exposure_and_limit_settings_are_checked_before_loading(files, capsys):
    base = ["serve", "--checkpoint", str(files["ckpt"]), "--backbone", str(files["backbone"])]
    cases = [
        (["--host", "0.0.0.0"], "--token SECRET"),
        (["--host", "0.0.0.0", "--token", "t", "--no-auth"], "choose one"),
        (["--token", " "], "--token: empty"),
        (["serve.max_boxes=0"], "serve.max_boxes must be ≥ 1"),
        (["serve.port=70000"], "serve.port must be in [1, 65535]"),
        (["serve.max_boxez=3"], "serve.max_boxes"),
    ]
    for extra, needle in cases:
        assert main(base + extra) == 1, extra
        err = capsys.readouterr().err
        assert err.startswith("error:") and needle in err and "Traceback" not in err, (extra, err)
    missing = ["serve", "--checkpoint", str(files["root"] / "nope.safetensors"), "--backbone", str(files["backbone"]),
               "--port", str(free_port())]
    assert main(missing) == 1
    assert "nope.safetensors: checkpoint not found" in capsys.readouterr().err
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        assert main(base + ["--port", str(taken.getsockname()[1])]) == 1
    assert "cannot listen there" in capsys.readouterr().err


@pytest.mark.slow   # three model loads (the parent's check, two workers): ~40 s on a busy 2-core machine
def test_two_workers_serve_and_stop_on_sigterm(files):
    srv = Server(files["ckpt"], files["backbone"], "--workers", "2", log=files["root"] / "workers.log")
    try:
        children = Path(f"/proc/{srv.proc.pid}/task/{srv.proc.pid}/children").read_text().split()
        workers = [p for p in children if "moca3d_cli" in Path(f"/proc/{p}/cmdline").read_text()
                   or "multiprocessing" in Path(f"/proc/{p}/cmdline").read_text()]
        assert len(workers) >= 2, children
        c = Client(srv.url)
        status, info = c.json("GET", "/v1/model")
        assert status == 200 and info["workers"] == 2
        status, body = c.predict(files["png"], [[10, 20, 80, 100]])
        assert status == 200 and body["results"][0]["valid"]
    finally:
        assert srv.stop() == 0, srv.log.read_text()[-2000:]


def test_sigterm_drains_the_request_in_flight_and_exits_0(server, files):
    """Last: it ends the module's server."""
    body, kind = multipart({"boxes": "[[10, 20, 80, 100]]"}, {"image": ("x.png", files["png"])})
    s = socket.create_connection(("127.0.0.1", server.port), timeout=30)
    head = (f"POST /v1/predict HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer {TOKEN}\r\n"
            f"Content-Type: {kind}\r\n"
            f"Content-Length: {len(body)}\r\n\r\n").encode()
    s.sendall(head + body[:100])          # the request is in flight: headers read, body still arriving
    time.sleep(0.5)
    server.proc.send_signal(signal.SIGTERM)
    time.sleep(0.5)
    s.sendall(body[100:])
    response = b""
    while chunk := s.recv(65536):
        response += chunk
        if b"\r\n\r\n" in response and b'"results"' in response and response.rstrip().endswith(b"}"):
            break
    s.close()
    assert response.startswith(b"HTTP/1.1 200"), response[:300]
    assert json.loads(response.split(b"\r\n\r\n", 1)[1])["results"][0]["valid"]
    assert server.proc.wait(timeout=60) == 0, server.log.read_text()[-2000:]
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", server.port), timeout=2).close()
