"""The page at `/` driven in headless Chromium (Debian's `chromium`; skipped with a reason where none is
installed — `.ci/run` installs it): upload a synthetic image, draw a box with mouse events, click Predict,
and check that the cuboid is drawn (pixels change inside the box, around the corners the server answered)
and that the table shows the server's numbers.

Chromium is driven over the DevTools protocol on a pipe (`--remote-debugging-pipe`: JSON messages,
NUL-separated, on file descriptors 3 and 4), so no WebDriver or websocket library is needed.
"""

import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_serve import Server, tiny_model

from moca3d_cli.serve.client import Client

STATIC = Path(__file__).resolve().parents[1] / "moca3d_cli" / "serve" / "static"
BROWSER = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(BROWSER is None, reason="no chromium on PATH (Debian: apt-get install -y chromium; "
                                                        ".ci/run installs it)")
VIEW_W, VIEW_H = 1280, 1000


class DevTools:
    """A headless Chromium and one page, spoken to over the DevTools protocol on a pipe."""

    def __init__(self, profile: Path, log: Path):
        cmd_r, cmd_w = os.pipe()
        out_r, out_w = os.pipe()
        # The browser reads commands on fd 3 and writes answers on fd 4; its ends move above 9 first, so that
        # putting one on 3 or 4 never overwrites the other.
        cmd_r, out_w = (self._above_9(fd) for fd in (cmd_r, out_w))
        script = f'exec "$@" 3<&{cmd_r} 4>&{out_w} {cmd_r}<&- {out_w}>&-'
        with open(log, "wb") as err:
            self.proc = subprocess.Popen(
                ["bash", "-c", script, "bash", BROWSER, "--headless", "--no-sandbox", "--disable-gpu",
                 "--remote-debugging-pipe", f"--user-data-dir={profile}", "--no-first-run",
                 "--disable-extensions", "--hide-scrollbars", "about:blank"],
                pass_fds=(cmd_r, out_w), stdin=subprocess.DEVNULL, stdout=err, stderr=err)
        os.close(cmd_r)
        os.close(out_w)
        self.cmd, self.out, self.buffer, self.next_id, self.session = cmd_w, out_r, b"", 0, None
        self.requested: list[str] = []       # every URL the page asked for (Network.requestWillBeSent)
        try:
            target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
            self.session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
            self.send("Emulation.setDeviceMetricsOverride", {"width": VIEW_W, "height": VIEW_H,
                                                             "deviceScaleFactor": 1, "mobile": False})
            for domain in ("Page", "DOM", "Runtime", "Network"):
                self.send(f"{domain}.enable")
        except BaseException:
            self.close()
            raise

    @staticmethod
    def _above_9(fd: int) -> int:
        high = fcntl.fcntl(fd, fcntl.F_DUPFD, 10)
        os.close(fd)
        return high

    def send(self, method: str, params: dict | None = None, timeout_s: float = 30.0) -> dict:
        self.next_id += 1
        message = {"id": self.next_id, "method": method, "params": params or {}}
        if self.session:
            message["sessionId"] = self.session
        os.write(self.cmd, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + timeout_s
        while True:
            while b"\0" not in self.buffer:
                left = deadline - time.monotonic()
                ready, _, _ = select.select([self.out], [], [], max(left, 0))
                assert ready, f"{method}: no answer from chromium within {timeout_s} s"
                chunk = os.read(self.out, 1 << 20)
                assert chunk, f"{method}: chromium closed the pipe"
                self.buffer += chunk
            raw, self.buffer = self.buffer.split(b"\0", 1)
            reply = json.loads(raw)
            if reply.get("method") == "Network.requestWillBeSent":
                self.requested.append(reply["params"]["request"]["url"])
            if reply.get("id") == self.next_id:
                assert "error" not in reply, (method, reply["error"])
                return reply["result"]

    def js(self, expression: str):
        result = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                                "awaitPromise": True})
        assert "exceptionDetails" not in result, result["exceptionDetails"]
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout_s: float = 60.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            value = self.js(expression)
            if value:
                return value
            time.sleep(0.1)
        raise AssertionError(f"not true within {timeout_s} s: {expression}; status: {self.js(STATUS)!r}")

    def viewport(self, width: int, height: int, mobile: bool) -> None:
        """The window of a phone (mobile: touch, narrow) or a desktop."""
        self.send("Emulation.setDeviceMetricsOverride", {"width": width, "height": height, "deviceScaleFactor": 1,
                                                         "mobile": mobile})

    def mouse(self, kind: str, x: float, y: float, buttons: int = 1) -> None:
        self.send("Input.dispatchMouseEvent", {"type": kind, "x": x, "y": y, "button": "left",
                                               "buttons": buttons, "clickCount": 1})

    def screenshot(self) -> np.ndarray:
        png = base64.b64decode(self.send("Page.captureScreenshot", {"format": "png"})["data"])
        return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)

    def close(self) -> None:
        os.close(self.cmd)
        os.close(self.out)
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


STATUS = "document.getElementById('status').textContent"
DETECTIONS = [{"bbox": [100, 70, 140, 120], "score": 0.9, "category_id": 1},
              {"bbox": [20, 140, 80, 60], "score": 0.7, "category_id": 2}]
K = [[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]]


def synthetic_photo(path: Path) -> np.ndarray:
    """A 320x240 scene: a lit box on a floor, as a person would photograph one (not noise)."""
    image = np.zeros((240, 320, 3), np.uint8)
    image[:] = (70, 90, 110)
    image[150:] = (60, 120, 80)
    cv2.fillConvexPoly(image, np.array([[110, 90], [200, 80], [230, 110], [140, 120]]), (200, 200, 210))
    cv2.fillConvexPoly(image, np.array([[110, 90], [140, 120], [140, 190], [110, 160]]), (120, 120, 140))
    cv2.fillConvexPoly(image, np.array([[140, 120], [230, 110], [230, 180], [140, 190]]), (160, 160, 180))
    cv2.imwrite(str(path), image)
    return image


class Page:
    """The page as a person uses it: pick a photo, drag boxes, press Predict."""

    def __init__(self, browser: DevTools, url: str, photo: Path | None):
        self.browser = browser
        browser.send("Page.navigate", {"url": url + "/"})
        browser.wait_for("document.readyState === 'complete' && !!document.getElementById('file')")
        if photo is not None:
            self.choose(photo)
            browser.wait_for(f"{STATUS}.includes('Drag a box')")
            self.measure()

    def choose(self, path: Path) -> None:
        """Pick a file in the page's file input, as the file dialog would."""
        node = self.browser.send("Runtime.evaluate", {"expression": "document.getElementById('file')"})["result"]
        self.browser.send("DOM.setFileInputFiles", {"files": [str(path)], "objectId": node["objectId"]})

    def measure(self) -> None:
        self.rect = json.loads(self.browser.js(
            "JSON.stringify(document.getElementById('canvas').getBoundingClientRect())"))
        self.scale = self.rect["width"] / self.browser.js("document.getElementById('canvas').width")

    def screen(self, x: float, y: float) -> tuple[float, float]:
        """Image pixels -> viewport (CSS) pixels."""
        return self.rect["left"] + x * self.scale, self.rect["top"] + y * self.scale

    def drag_box(self, box) -> list[float]:
        """Corner to corner in a few moves, as a hand would; -> the box as the page recorded it."""
        (x0, y0), (x1, y1) = self.screen(box[0], box[1]), self.screen(box[2], box[3])
        self.browser.mouse("mousePressed", x0, y0)
        for t in np.linspace(0.2, 1.0, 5):
            self.browser.mouse("mouseMoved", x0 + t * (x1 - x0), y0 + t * (y1 - y0))
        self.browser.mouse("mouseReleased", x1, y1, buttons=0)
        return json.loads(self.browser.wait_for("[...document.querySelectorAll('#boxes li')].length > 0 && "
                                                "[...document.querySelectorAll('#boxes li')].at(-1).dataset.box"))

    def click(self, selector: str) -> None:
        self.browser.js(f"document.querySelector({selector!r}).scrollIntoView({{block: 'center'}})")
        r = json.loads(self.browser.js(f"JSON.stringify(document.querySelector({selector!r}).getBoundingClientRect())"))
        cx, cy = r["left"] + r["width"] / 2, r["top"] + r["height"] / 2
        self.browser.mouse("mousePressed", cx, cy)
        self.browser.mouse("mouseReleased", cx, cy, buttons=0)

    def type(self, selector: str, text: str) -> None:
        """Click into a field and type, as the keyboard would."""
        self.click(selector)
        self.browser.send("Input.insertText", {"text": text})

    def predict(self, expect: str = "cuboid") -> list[list[str]]:
        """Click Predict; -> the results table's cells once the answer is drawn (`expect`: the status awaited)."""
        self.browser.js("document.getElementById('status').textContent = ''")
        self.click("#predict")
        self.browser.wait_for(f"{STATUS}.includes('cuboid') || {STATUS}.includes('error')")
        assert expect in self.browser.js(STATUS), self.browser.js(STATUS)
        return self.browser.js("[...document.querySelectorAll('#results tbody tr')].map("
                               "r => [...r.children].map(c => c.textContent))")

    def results_shown(self) -> bool:
        return not self.browser.js("document.getElementById('results').hidden")

    def boxes(self) -> list:
        return self.browser.js("[...document.querySelectorAll('#boxes li')].map(li => JSON.parse(li.dataset.box))")


def test_page_draws_the_cuboid_and_tabulates_the_servers_numbers(tmp_path):
    ckpt, backbone = tiny_model(tmp_path)
    photo = tmp_path / "scene.png"
    synthetic_photo(photo)
    server = Server(ckpt, backbone, log=tmp_path / "server.log")
    try:
        browser = DevTools(tmp_path / "profile", tmp_path / "chromium.log")
        try:
            page = Page(browser, server.url, photo)
            box = page.drag_box([90, 60, 250, 205])
            np.testing.assert_allclose(box, [90, 60, 250, 205], atol=1.0)
            before = browser.screenshot()
            cells = page.predict()
            after = browser.screenshot()
            # A detector's COCO list pasted instead, and intrinsics typed in.
            page.click("#detections-toggle")
            page.type("#detections", json.dumps(DETECTIONS))
            page.click("#use-detections")
            for field, value in zip(("fx", "fy", "cx", "cy"), (K[0][0], K[1][1], K[0][2], K[1][2]), strict=True):
                page.type(f"#{field}", str(value))
            cells_k = page.predict()
            note = browser.js("document.getElementById('camera-note').textContent")
            browser.js("1")          # the last events in
        finally:
            browser.close()
        client = Client(server.url)
        status, answer = client.predict(photo.read_bytes(), [box])
        status_k, answer_k = client.json("POST", "/v1/predict", {
            "image": base64.b64encode(photo.read_bytes()).decode(), "detections": DETECTIONS, "K": K})
    finally:
        server.stop()
    assert status == 200
    # Offline: the page, its script and style, and the prediction all came from this server.
    assert {u.split("?")[0] for u in browser.requested} >= {server.url + "/", server.url + "/static/app.js",
                                                            server.url + "/v1/predict"}, browser.requested
    assert all(u.startswith((server.url + "/", "blob:", "data:")) for u in browser.requested), browser.requested
    assert status_k == 200 and note.startswith("Metric sizes and distances for the K given")
    assert [row[0] for row in cells_k] == ["#0", "#1"]
    for row, res in zip(cells_k, answer_k["results"], strict=True):
        np.testing.assert_allclose([float(v) for v in row[1:4]], res["cuboid"]["dimensions_m"], atol=6e-4)
    [result] = answer["results"]
    # The table: one row, the server's size, distance and centre to the 3 decimals it shows.
    assert len(cells) == 1 and cells[0][0] == "#0"
    dims = [float(v) for v in cells[0][1:4]]
    np.testing.assert_allclose(dims, result["cuboid"]["dimensions_m"], atol=6e-4)
    assert abs(float(cells[0][4]) - float(np.linalg.norm(result["cuboid"]["center_cam_m"]))) < 6e-4
    np.testing.assert_allclose([float(v) for v in cells[0][5].split(",")], result["cuboid"]["center_cam_m"],
                               atol=6e-4)
    # The drawing: pixels inside the box change, and they change where the server put the corners.
    changed = (np.abs(after.astype(int) - before.astype(int)).sum(axis=2) > 60)

    def region(x_a, y_a, x_b, y_b):
        (u0, v0), (u1, v1) = page.screen(x_a, y_a), page.screen(x_b, y_b)
        return changed[int(v0):int(np.ceil(v1)), int(u0):int(np.ceil(u1))]

    assert region(*box).sum() > 30, "nothing drawn inside the box"
    for u, v in result["corners_px"]:
        assert region(u - 6, v - 6, u + 6, v + 6).any(), f"no mark near the corner ({u:.1f}, {v:.1f})"


# What a person sees of the layout: widths, the canvas's size, and how many lines each text takes.
FITS = """(() => {
  const t = document.getElementById('results'), c = document.getElementById('canvas');
  const lines = (el) => { const r = document.createRange(); r.selectNodeContents(el);
                          return new Set([...r.getClientRects()].map(q => Math.round(q.top))).size; };
  return JSON.stringify({view: document.documentElement.clientWidth, page: document.documentElement.scrollWidth,
    table: t.getBoundingClientRect().right, table_scroll: t.scrollWidth, table_w: t.getBoundingClientRect().width,
    canvas: [c.getBoundingClientRect().width, c.getBoundingClientRect().height],
    legend: document.getElementById('legend').getBoundingClientRect().height,
    cell_lines: [...t.querySelector('tbody tr').children].map(lines),
    note_lines: lines(document.getElementById('camera-note'))});
})()"""


@pytest.mark.parametrize("width,height,mobile", [(390, 844, True), (1280, 1000, False)])
def test_the_example_on_a_phone_and_a_desktop(tmp_path, width, height, mobile):
    """At 390 px the canvas was 10 x 3 px and the table wrapped a word per line; a first visit was an empty box."""
    ckpt, backbone = tiny_model(tmp_path)
    server = Server(ckpt, backbone, log=tmp_path / "server.log")
    try:
        browser = DevTools(tmp_path / "profile", tmp_path / "chromium.log")
        try:
            browser.viewport(width, height, mobile)
            page = Page(browser, server.url, None)
            page.click("#example")
            browser.wait_for(f"{STATUS}.includes('Press Predict')")
            example = json.loads((STATIC / "example.json").read_text())
            assert len(page.boxes()) == len(example["detections"])
            cells = page.predict()
            fit = json.loads(browser.js(FITS))
            picture = browser.screenshot()
        finally:
            browser.close()
    finally:
        server.stop()
    assert len(cells) == len(example["detections"])
    # The picture takes the width (less the margins) at its own aspect; nothing is wider than the window.
    assert fit["canvas"][0] >= 0.85 * min(width, 900) - 40, fit
    assert abs(fit["canvas"][1] - fit["canvas"][0] * example["height"] / example["width"]) < 2, fit
    assert fit["page"] <= fit["view"] and fit["table"] <= fit["view"] and fit["table_scroll"] <= fit["table_w"] + 1, fit
    # The numbers stay on one line each (a centre coordinate a line), the note reads as a sentence, not a word
    # per line.
    assert fit["cell_lines"] == [1, 1, 1, 1, 1, 3] and fit["note_lines"] <= 4, fit
    assert fit["legend"] > 0 and picture.shape[1] == width


def test_results_cleared_on_error_and_new_file_pasted_detections_clipped(tmp_path):
    ckpt, backbone = tiny_model(tmp_path)
    photo = tmp_path / "scene.png"
    synthetic_photo(photo)                                  # 320 x 240
    (tmp_path / "notes.png").write_text("not a picture at all")
    server = Server(ckpt, backbone, log=tmp_path / "server.log")
    try:
        browser = DevTools(tmp_path / "profile", tmp_path / "chromium.log")
        try:
            page = Page(browser, server.url, photo)
            page.click("#detections-toggle")
            page.type("#detections", json.dumps([{"bbox": [300, 200, 40, 60], "score": 0.9},
                                                 {"bbox": [400, 10, 20, 20], "score": 0.8},
                                                 {"bbox": [20, 30, 50, 40], "score": 0.7}]))
            page.click("#use-detections")
            taken = browser.js(STATUS)
            clipped = page.boxes()
            page.predict()
            first = page.results_shown()
            page.type("#fx", "1e9")             # a K that is no camera: the server refuses it
            page.type("#fy", "1e9")
            page.predict(expect="error")
            after_error = page.results_shown()
            for field in ("fx", "fy"):
                browser.js(f"document.getElementById('{field}').value = ''")
            page.predict()
            page.choose(tmp_path / "notes.png")
            browser.wait_for(f"{STATUS}.includes('not a picture')")
            after_bad_file = {"boxes": page.boxes(), "results": page.results_shown(),
                              "predict_disabled": browser.js("document.getElementById('predict').disabled")}
        finally:
            browser.close()
    finally:
        server.stop()
    assert clipped == [[300, 200, 320, 240], [20, 30, 70, 70]], clipped
    assert "2 detection(s) taken, 1 clipped to the picture, 1 outside it left out" in taken, taken
    assert first and not after_error
    assert after_bad_file == {"boxes": [], "results": False, "predict_disabled": True}, after_bad_file


def screenshots(url: str, out_dir: Path, sizes=((390, 844, True), (1280, 1000, False))) -> list[Path]:
    """docs/serve.md's pictures: the example button pressed and predicted, on a phone and on a desktop, each the
    whole page tall (`serve_<width>.png`)."""
    import tempfile

    written = []
    with tempfile.TemporaryDirectory() as tmp:
        browser = DevTools(Path(tmp) / "profile", Path(tmp) / "chromium.log")
        try:
            for width, height, mobile in sizes:
                browser.viewport(width, height, mobile)
                page = Page(browser, url, None)
                page.click("#example")
                browser.wait_for(f"{STATUS}.includes('Press Predict')")
                page.predict()
                tall = browser.js("document.documentElement.scrollHeight")
                browser.viewport(width, max(height, int(tall)), mobile)
                browser.js("window.scrollTo(0, 0)")
                path = out_dir / f"serve_{width}.png"
                path.write_bytes(cv2.imencode(".png", browser.screenshot())[1].tobytes())
                written.append(path)
        finally:
            browser.close()
    return written


def test_the_screenshot_script_writes_both_widths(tmp_path):
    ckpt, backbone = tiny_model(tmp_path)
    server = Server(ckpt, backbone, log=tmp_path / "server.log")
    try:
        paths = screenshots(server.url, tmp_path, sizes=((390, 844, True),))
    finally:
        server.stop()
    shot = cv2.imread(str(paths[0]))
    assert paths[0].name == "serve_390.png" and shot.shape[1] == 390 and shot.shape[0] >= 844


if __name__ == "__main__":
    # The screenshots in docs/serve.md, against a running server (the demo model):
    #   python tests/test_serve_browser.py URL OUT_DIR      -> OUT_DIR/serve_390.png, OUT_DIR/serve_1280.png
    import sys

    for written in screenshots(sys.argv[1], Path(sys.argv[2])):
        print(written)
