"""What one TCP connection may hold: a deadline for its request head, and one log line when the process runs
out of file descriptors.

uvicorn closes a connection idle between requests after `timeout_keep_alive`, but a connection that never
sends a complete request head (silent, or one header byte a second) is held forever: enough of them use up
the process's file limit, `/healthz` stops answering, and asyncio's accept loop logs `Too many open files`
with a traceback on every try, filling the log. `HeadTimeoutProtocol` closes a connection whose request head is not in
within `head_timeout_s` of its opening (or of its previous response); `quiet_emfile` logs the first EMFILE
and a count every minute, never a traceback.
"""

from __future__ import annotations

import asyncio
import errno
import resource
import time

from uvicorn.protocols.http.h11_impl import H11Protocol

from ..console import log

# The request head's deadline: a client on a slow link sends its few hundred bytes of headers in well under it.
HEAD_TIMEOUT_S = 10.0
# How often a run of EMFILE errors is summarised after the first line.
EMFILE_REPORT_S = 60.0


class HeadTimeoutProtocol(H11Protocol):
    """uvicorn's h11 protocol, closing a connection that has not sent a whole request head within
    `head_timeout_s` (class attribute, set by `configure`) of opening or of its last response."""

    head_timeout_s = HEAD_TIMEOUT_S

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        self._head_timer = self.loop.call_later(self.head_timeout_s, self._head_expired)

    def _head_expired(self) -> None:
        if self.cycle is None or self.cycle.response_complete:
            self.transport.close()      # no request in hand: nothing to answer, the socket is freed

    def handle_events(self) -> None:
        had_cycle = self.cycle
        super().handle_events()
        if self.cycle is not had_cycle and self._head_timer is not None:     # a whole head arrived
            self._head_timer.cancel()
            self._head_timer = None

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._head_timer = self.loop.call_later(self.head_timeout_s, self._head_expired)

    def connection_lost(self, exc) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None
        super().connection_lost(exc)


def configure(head_timeout_s: float) -> type[HeadTimeoutProtocol]:
    HeadTimeoutProtocol.head_timeout_s = float(head_timeout_s)
    return HeadTimeoutProtocol


def raise_file_limit() -> int:
    """The soft open-file limit raised to the hard one (more connections before EMFILE); returns it."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != resource.RLIM_INFINITY and soft < hard:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
            soft = hard
        except (ValueError, OSError):
            pass
    return soft


def quiet_emfile(loop: asyncio.AbstractEventLoop) -> None:
    """On `loop`: an out-of-descriptors error (EMFILE/ENFILE, from accept) logs one line, then one count per
    EMFILE_REPORT_S; every other error goes to the handler there was."""
    previous = loop.get_exception_handler()
    state = {"first": True, "count": 0, "since": time.monotonic()}

    def handler(loop, context):
        exc = context.get("exception")
        if not (isinstance(exc, OSError) and exc.errno in (errno.EMFILE, errno.ENFILE)):
            return previous(loop, context) if previous else loop.default_exception_handler(context)
        state["count"] += 1
        now = time.monotonic()
        if state["first"]:
            state["first"] = False
            log(f"serve: out of file descriptors ({errno.errorcode[exc.errno]}, limit "
                f"{resource.getrlimit(resource.RLIMIT_NOFILE)[0]}): new connections wait until idle ones close")
        elif now - state["since"] >= EMFILE_REPORT_S:
            log(f"serve: {state['count']} more accepts failed for want of file descriptors in "
                f"{now - state['since']:.0f} s")
        else:
            return
        state["count"], state["since"] = 0, now

    loop.set_exception_handler(handler)
