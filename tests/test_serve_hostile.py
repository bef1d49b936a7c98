"""The fourth hostile round on `moca3d serve` (a real server on 127.0.0.1, bounded traffic): huge integers and deep
nesting in JSON bodies and form fields, intrinsics that are no camera, foreign `Host` names and cross-origin POSTs,
silent and slow-header connections, running out of file descriptors, and the decoded-pixel budget. Every case is a
clean 4xx naming its field (or a closed socket), no traceback in the log, and the server answers correctly after.
"""

import asyncio
import base64
import json
import resource
import socket
import time

import pytest
from test_serve import Server, tiny_model

from moca3d_cli.serve.client import Client, multipart
from moca3d_cli.serve.limits import PixelBudget, PixelsBusy

OK_BOX = "[[10, 20, 80, 100]]"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    import cv2
    import numpy as np

    root = tmp_path_factory.mktemp("hostile")
    ckpt, backbone = tiny_model(root)
    rgb = np.random.default_rng(0).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    big = np.zeros((1000, 1000, 3), dtype=np.uint8)
    return {"root": root, "ckpt": ckpt, "backbone": backbone,
            "png": cv2.imencode(".png", rgb)[1].tobytes(), "big_png": cv2.imencode(".png", big)[1].tobytes()}


@pytest.fixture(scope="module")
def server(files):
    srv = Server(files["ckpt"], files["backbone"], "serve.head_timeout_s=1.5", "serve.keep_alive_s=1",
                 "serve.max_image_pixels=1000000", "serve.max_decoded_pixels=2000000", "serve.max_boxes=5",
                 "serve.request_timeout_s=60", "--allowed-host", "moca.example", log=files["root"] / "server.log")
    yield srv
    srv.stop()


def form(fields: dict, image: bytes) -> dict:
    body, kind = multipart(fields, {"image": ("x.png", image)})
    return {"method": "POST", "path": "/v1/predict", "body": body, "content_type": kind}


def body_json(payload) -> dict:
    raw = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
    return {"method": "POST", "path": "/v1/predict", "body": raw, "content_type": "application/json"}


def hostile_bodies(png: bytes) -> list:
    """(what, request, status, field): numbers and nesting no parser step may turn into a 500."""
    image = base64.b64encode(png).decode()
    digits400, digits5000 = "1" + "0" * 399, "1" + "0" * 4999
    nested = "[" * 5000 + "]" * 5000
    no_camera = {"last row [0, 0, 0]": [[100, 0, 80], [0, 100, 60], [0, 0, 0]],
                 "last row [0, 0, -1]": [[100, 0, 80], [0, 100, 60], [0, 0, -1]],
                 "skew 1e300": [[100, 1e300, 80], [0, 100, 60], [0, 0, 1]],
                 "negative focal": [[-100, 0, 80], [0, 100, 60], [0, 0, 1]]}
    return [
        ("400-digit box", form({"boxes": f"[[{digits400}, 20, 80, 100]]"}, png), 400, "boxes"),
        ("5000-digit K", form({"boxes": OK_BOX, "K": f"[[{digits5000}, 0, 1], [0, 1, 1], [0, 0, 1]]"}, png),
         400, "K"),
        ("400-digit score", body_json(f'{{"image": "{image}", "detections": [{{"bbox": [10, 20, 30, 40], '
                                      f'"score": {digits400}}}]}}'.encode()), 400, "request"),
        ("5000 nested [ as the body", body_json(nested.encode()), 400, "request"),
        ("5000 nested [ in boxes", form({"boxes": nested}, png), 400, "boxes"),
        ("5000 nested [ in K", form({"boxes": OK_BOX, "K": nested}, png), 400, "K"),
        ("an id nested 300 deep", body_json({"image": image, "detections": [
            {"bbox": [10, 20, 30, 40], "id": json.loads("[" * 300 + "]" * 300)}]}), 400, "detections[0].id"),
        *[(f"K {what}", form({"boxes": OK_BOX, "K": json.dumps(K)}, png), 400, "K") for what, K in no_camera.items()],
    ]


def test_huge_numbers_deep_nesting_and_no_camera_are_400s_naming_the_field(server, files):
    c = Client(server.url)
    for what, request, status, field in hostile_bodies(files["png"]):
        got, _, raw = c.request(**request)
        body = json.loads(raw)
        assert (got, body.get("field")) == (status, field), (what, got, body)
    # 10**30 as a detection id is a number like any other: echoed, not a 500.
    raw = (f'{{"image": "{base64.b64encode(files["png"]).decode()}", "detections": '
           f'[{{"bbox": [10, 20, 30, 40], "id": {10 ** 30}}}]}}').encode()
    status, _, answer = c.request("POST", "/v1/predict", raw, "application/json")
    assert status == 200 and json.loads(answer)["results"][0]["id"] == 1e30
    log = server.log.read_text()
    assert "Traceback" not in log and "RecursionError" not in log and "OverflowError" not in log, log[-2000:]
    assert c.predict(files["png"], [[10, 20, 80, 100]])[0] == 200


def test_a_foreign_host_and_a_cross_origin_post_are_refused(server, files):
    c = Client(server.url)
    for host in ("evil.example", "evil.example:8000", "127.0.0.2"):
        status, _, raw = c.request("GET", "/v1/model", headers={"Host": host})
        assert status == 400 and json.loads(raw)["field"] == "Host", (host, raw)
    for host in ("127.0.0.1", f"127.0.0.1:{server.port}", f"localhost:{server.port}", "moca.example"):
        assert c.request("GET", "/v1/model", headers={"Host": host})[0] == 200, host
    request = form({"boxes": OK_BOX}, files["png"])
    for headers in ({"Origin": "http://evil.example"}, {"Origin": "null"}, {"Sec-Fetch-Site": "cross-site"}):
        status, _, raw = c.request(**request, headers=headers)
        assert status == 403 and json.loads(raw)["field"] == "Origin", (headers, raw)
    same = {"Origin": f"http://127.0.0.1:{server.port}", "Sec-Fetch-Site": "same-origin"}
    assert c.request(**request, headers=same)[0] == 200


def _closed_within(sock: socket.socket, seconds: float, trickle: bytes = b"") -> float | None:
    """Seconds until the server closes `sock` (sending `trickle` a byte every 0.25 s meanwhile), or None."""
    t0 = time.monotonic()
    sock.settimeout(0.25)
    sent = 0
    while time.monotonic() - t0 < seconds:
        try:
            if sock.recv(1024) == b"":
                return time.monotonic() - t0
        except TimeoutError:
            pass
        except ConnectionResetError:
            return time.monotonic() - t0
        if sent < len(trickle):
            try:
                sock.send(trickle[sent:sent + 1])
            except (BrokenPipeError, ConnectionResetError):
                return time.monotonic() - t0
            sent += 1
    return None


def test_idle_and_slow_header_connections_are_closed(server):
    silent = socket.create_connection(("127.0.0.1", server.port))
    slow = socket.create_connection(("127.0.0.1", server.port))
    head = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: " + b"a" * 200 + b"\r\n\r\n"
    try:
        assert (_closed_within(silent, 8) or 99) < 8
        assert (_closed_within(slow, 8, head) or 99) < 8
    finally:
        silent.close()
        slow.close()
    kept = Client(server.url)
    assert kept.request("GET", "/healthz")[0] == 200
    assert (_closed_within(kept._conn.sock, 8) or 99) < 8      # idle after its answer: keep-alive ends


def test_the_decoded_pixel_budget_holds_under_concurrent_large_pictures(server, files):
    """Eight 1000x1000 pictures at once against a 2,000,000-pixel budget: all answered, never more than two
    decoded at a time."""
    import concurrent.futures

    def one(_):
        return Client(server.url).predict(files["big_png"], [[10, 20, 500, 600]])[0]

    with concurrent.futures.ThreadPoolExecutor(8) as pool:
        assert list(pool.map(one, range(8))) == [200] * 8
    status, stats = Client(server.url).json("GET", "/v1/stats")
    assert status == 200 and 1_000_000 <= stats["decoded_pixels_peak"] <= 2_000_000, stats


def test_a_full_pixel_budget_is_busy_after_its_wait():
    async def run():
        budget = PixelBudget(100, wait_s=0.2)
        await budget.take(80)
        with pytest.raises(PixelsBusy):
            await budget.take(30)
        waiter = asyncio.create_task(budget.take(30))
        await asyncio.sleep(0.05)
        await budget.give(80)
        await waiter
        return budget.used, budget.peak

    assert asyncio.run(run()) == (30, 80)


@pytest.mark.slow
def test_running_out_of_file_descriptors_is_one_log_line_and_the_server_recovers(files, monkeypatch):
    """600 silent connections against a 256-file limit: the head timeout frees them, /healthz answers again,
    and the log says so once (not a traceback per accept)."""
    limit = 256

    def low_limit():
        resource.setrlimit(resource.RLIMIT_NOFILE, (limit, limit))

    import subprocess
    real_popen = subprocess.Popen
    monkeypatch.setattr(subprocess, "Popen", lambda *a, **k: real_popen(*a, **k, preexec_fn=low_limit))
    srv = Server(files["ckpt"], files["backbone"], "serve.head_timeout_s=2", "serve.keep_alive_s=1",
                 log=files["root"] / "emfile.log")
    monkeypatch.undo()
    socks = []
    try:
        for _ in range(600):
            try:
                socks.append(socket.create_connection(("127.0.0.1", srv.port), timeout=2))
            except OSError:
                break
        deadline, status = time.monotonic() + 60, None
        while time.monotonic() < deadline and status != 200:
            try:
                status = Client(srv.url, timeout_s=2).request("GET", "/healthz")[0]
            except OSError:
                time.sleep(0.5)
        assert status == 200
    finally:
        for s in socks:
            s.close()
        assert srv.stop() == 0
    log = srv.log.read_text()
    assert log.count("out of file descriptors") == 1 and "Traceback" not in log, log[-3000:]
