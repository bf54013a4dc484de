"""The Origin check of every WebSocket handshake (ASGI middleware).

Browsers send cookies on cross-site WebSocket handshakes and do not apply CORS to
them, so without this check any web page a logged-in operator visits could open
``/api/v1/live`` or the ``/viser/`` scene (and press E-STOP or drag the arm) with the
operator's session. :class:`WebSocketOriginGuard` refuses, before the app sees it,
every WebSocket handshake whose ``Origin`` is neither the server's own (the ``Host``
the browser connected to) nor one of the ``allowed_origins`` setting; uvicorn turns
the refusal into an HTTP 403. Clients without an ``Origin`` header (scripts, the
Python client) are not browsers and are authenticated by their token as usual.

Example::

    >>> origin_allowed({"origin": "http://lab:8000", "host": "lab:8000"}, frozenset())
    True
    >>> origin_allowed({"origin": "https://evil.example", "host": "lab:8000"}, frozenset())
    False
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping

from starlette.types import ASGIApp, Receive, Scope, Send

__all__ = ["WebSocketOriginGuard", "normalize_origins", "origin_allowed"]

_log = logging.getLogger(__name__)
REFUSED: dict[str, int] = {"count": 0}
"""How many WebSocket handshakes were refused for their Origin (diagnostics)."""


def normalize_origins(origins: Iterable[str]) -> frozenset[str]:
    """Lower-cased origins without a trailing slash (``https://lab.example``)."""
    return frozenset(o.strip().rstrip("/").lower() for o in origins if o.strip())


def origin_allowed(headers: Mapping[str, str], allowed: frozenset[str]) -> bool:
    """Whether a handshake with these (lower-case-keyed) headers may proceed."""
    origin = headers.get("origin")
    if origin is None:
        return True  # not a browser: browsers always send Origin on WebSocket handshakes
    origin_l = origin.strip().rstrip("/").lower()
    if origin_l in allowed:
        return True
    host = headers.get("host", "").strip().lower()
    scheme, sep, netloc = origin_l.partition("://")
    return bool(sep) and scheme in ("http", "https") and bool(host) and netloc == host


class WebSocketOriginGuard:
    """ASGI middleware: close (1008, i.e. HTTP 403) foreign-Origin WebSocket handshakes."""

    def __init__(self, app: ASGIApp, allowed_origins: Iterable[str] = ()) -> None:
        self.app = app
        self.allowed = normalize_origins(allowed_origins)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "websocket":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1")
                   for k, v in scope.get("headers", [])}
        if origin_allowed(headers, self.allowed):
            await self.app(scope, receive, send)
            return
        REFUSED["count"] += 1
        _log.warning("refused a WebSocket handshake to %s from origin %r",
                     scope.get("path"), headers.get("origin"))
        msg = await receive()
        if msg["type"] == "websocket.connect":
            await send({"type": "websocket.close", "code": 1008, "reason": "origin not allowed"})
