"""Who may talk to the server through a browser: a `Host` allow-list and no cross-origin POST without the token.

A server on 127.0.0.1 is reachable from any web page the user opens: by DNS rebinding (a name of the
attacker's that resolves to 127.0.0.1, so the browser sends `Host: evil.example`) it can read `/v1/model`,
and a plain cross-origin form POST runs a prediction. The `Host` header names the address the client
meant: only loopback names, the listening address and `--allowed-host` names are served (400 otherwise).
A POST whose `Origin` (or `Sec-Fetch-Site`) says another site sent it is refused (403) unless it carries the
bearer token, which a cross-origin page cannot add without the CORS preflight this server never grants.
"""

from __future__ import annotations

import hmac
from urllib.parse import urlsplit

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
WILDCARD_ADDRESSES = ("0.0.0.0", "::", "")


def host_name(value: str) -> str:
    """The host of a `Host` header or an origin's netloc, without its port, lower case ('[::1]:8000' -> '::1')."""
    value = value.strip().lower()
    if value.startswith("["):
        return value[1:value.find("]")] if "]" in value else value
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


def allowed_hosts(listen_host: str, extra: list[str] | None = None) -> frozenset[str]:
    """Loopback names, the address the server listens on (unless a wildcard) and `extra` (`*`: any)."""
    names = set(LOOPBACK_NAMES) | {host_name(h) for h in (extra or [])}
    if listen_host not in WILDCARD_ADDRESSES:
        names.add(host_name(listen_host) if listen_host.count(":") <= 1 else listen_host.lower())
    return frozenset(names)


class HostGuard:
    """ASGI middleware: the `Host` allow-list, then the cross-origin POST rule (see the module's text)."""

    def __init__(self, app, allowed: frozenset[str], token: str | None, respond):
        self.app, self.allowed, self.respond = app, allowed, respond
        self.expected = None if token is None else f"Bearer {token}".encode()

    def _host_ok(self, host: str) -> bool:
        return "*" in self.allowed or host_name(host) in self.allowed

    def _cross_origin(self, headers: dict, host: str) -> bool:
        site = headers.get(b"sec-fetch-site", b"").decode("latin-1").lower()
        if site in ("cross-site", "same-site"):
            return True
        origin = headers.get(b"origin")
        if origin is None:
            return False
        origin = origin.decode("latin-1")
        if origin == "null":                      # a sandboxed frame or a file:// page
            return True
        return urlsplit(origin).netloc.lower() != host.strip().lower()

    def _authorised(self, headers: dict) -> bool:
        given = headers.get(b"authorization")
        return self.expected is not None and given is not None and hmac.compare_digest(given, self.expected)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope["headers"])
        host = headers.get(b"host", b"").decode("latin-1")
        if not self._host_ok(host):
            return await self.respond(400, f"Host: {host[:80]!r} is not a name of this server (serve answers "
                                           f"loopback names and --allowed-host NAME)", "Host")(scope, receive, send)
        if scope["method"] not in ("GET", "HEAD", "OPTIONS") and self._cross_origin(headers, host) \
                and not self._authorised(headers):
            return await self.respond(403, "Origin: a cross-origin request may not POST here without the bearer "
                                           "token", "Origin")(scope, receive, send)
        return await self.app(scope, receive, send)
