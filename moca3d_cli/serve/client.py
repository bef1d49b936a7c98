"""A minimal client of `moca3d serve` on the standard library (what the tests and benchmarks/serve.py use).

    from moca3d_cli.serve.client import Client
    status, body = Client("http://127.0.0.1:8000").predict(open("street.jpg", "rb").read(), [[512, 300, 780, 470]])
"""

from __future__ import annotations

import http.client
import json
import uuid
from urllib.parse import urlsplit


def multipart(fields: dict, files: dict) -> tuple[bytes, str]:
    """-> (body, content type) of a multipart/form-data request; `files` maps a field to (filename, bytes)."""
    boundary = uuid.uuid4().hex
    parts = []
    for name, value in fields.items():
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode())
    for name, (filename, data) in files.items():
        parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="{filename}"\r\n'
                     f"Content-Type: application/octet-stream\r\n\r\n".encode() + data + b"\r\n")
    parts.append(f"--{boundary}--\r\n".encode())
    return b"".join(parts), f"multipart/form-data; boundary={boundary}"


class Client:
    """One keep-alive connection to a server (not thread-safe: one Client per thread)."""

    def __init__(self, url: str, token: str | None = None, timeout_s: float = 60.0):
        parts = urlsplit(url)
        self.host, self.port, self.timeout_s = parts.hostname, parts.port or 80, timeout_s
        self.token = token
        self._conn: http.client.HTTPConnection | None = None

    def request(self, method: str, path: str, body: bytes | None = None, content_type: str | None = None,
                headers: dict | None = None) -> tuple[int, dict, bytes]:
        """-> (status, headers, raw body); reconnects once if the kept-alive connection was closed."""
        head = dict(headers or {})
        if content_type:
            head["Content-Type"] = content_type
        if self.token:
            head["Authorization"] = f"Bearer {self.token}"
        for attempt in (0, 1):
            if self._conn is None:
                self._conn = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout_s)
            try:
                self._conn.request(method, path, body=body, headers=head)
                response = self._conn.getresponse()
                return response.status, dict(response.getheaders()), response.read()
            except (ConnectionError, http.client.BadStatusLine):
                self.close()
                if attempt:
                    raise
        raise AssertionError("unreachable")

    def json(self, method: str, path: str, payload=None, **kwargs) -> tuple[int, dict]:
        body = None if payload is None else json.dumps(payload).encode()
        status, _, raw = self.request(method, path, body, "application/json" if body else None, **kwargs)
        return status, json.loads(raw) if raw else {}

    def predict(self, image: bytes, boxes, K=None, overlay: bool = False, filename: str = "image.png"
                ) -> tuple[int, dict]:
        """POST /v1/predict as a multipart form -> (status, parsed JSON answer)."""
        fields = {"boxes": json.dumps([list(map(float, b)) for b in boxes])}
        if K is not None:
            fields["K"] = json.dumps([list(map(float, row)) for row in K])
        if overlay:
            fields["overlay"] = "true"
        body, kind = multipart(fields, {"image": (filename, image)})
        status, _, raw = self.request("POST", "/v1/predict", body, kind)
        return status, json.loads(raw)

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None
