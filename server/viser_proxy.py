"""Authenticated relay of the loopback-only Viser server under ``/viser/``.

Viser has no authentication, so :class:`server.scene.Scene` binds to 127.0.0.1, refuses
(403) every request without its per-process access key, and the lab server relays it
behind the console login, presenting that key upstream (``upstream_headers``, by default
``Scene.relay_headers()``); the key is never sent to the browser:

* ``GET /viser`` → 307 to ``/viser/`` (so the page's relative URLs resolve under the
  prefix);
* ``GET /viser/<path>`` → ``GET http://127.0.0.1:<viser port>/<path>`` (viser serves
  its whole client as one ``index.html``; bytes, ``Content-Type`` and
  ``Content-Encoding`` are passed through unchanged);
* WebSocket ``/viser`` and ``/viser/<path>`` → ``ws://127.0.0.1:<viser port>/<path>``,
  the ``viser-v<version>`` subprotocol offered by the browser is offered upstream and
  the one viser selects is returned to the browser; binary (and text) frames are
  pumped both ways; a close on either side closes the other with the same code.

Where the browser connects: viser's client (``client/src/App.tsx``,
``getDefaultServerFromUrl``) takes ``window.location.href``, swaps ``http`` → ``ws``,
drops the query string and strips **one trailing slash**. Loading ``/viser/``
therefore opens the WebSocket at ``/viser`` (no slash), which is why both ``/viser``
and ``/viser/...`` accept WebSockets here. (A ``?websocket=`` query parameter would
override the URL; the client also rewrites the address bar to
``?websocket=ws://host/viser`` because the URL differs from ``host`` — harmless.)

WebSocket handshakes carrying a browser ``Origin`` other than the server's own (or one
of ``allowed_origins``) are closed with 1008 before accept: browsers send the session
cookie on cross-site WebSocket handshakes, and the scene's gizmo and E-STOP command
the arms.

Auth is the caller's FastAPI dependency (e.g. the console's session-cookie/bearer
check from ``server.deps``), attached to every route; it must work for both HTTP and
WebSocket connections, i.e. take ``starlette.requests.HTTPConnection`` (or
``Cookie``/``Header`` parameters), not ``Request`` — ``server.deps.require_role(...)``
does. Raising ``HTTPException`` refuses HTTP with that status and the WebSocket
handshake with the same HTTP status (Starlette's denial response, before accept);
:func:`ws_guard` adapts a plain ``conn -> bool`` check (refused WebSockets are closed
with 1008 before accept, which uvicorn sends as HTTP 403).

Read-only viewers: with ``can_control`` (a ``conn -> bool`` check, may be async), a
WebSocket whose caller may not command the arms still sees the whole scene, but the
relay forwards only its camera messages (:data:`VIEW_ONLY_CLIENT_MESSAGES`) upstream;
gizmo drags, button clicks (E-STOP), GUI edits, uploads and share requests are dropped
(and counted in :data:`DROPPED_VIEW_ONLY`). The lab server mounts the relay for the
``viewer`` role and lets only ``operator`` and above drive the arm this way.

Examples:
    >>> from fastapi import FastAPI
    >>> app = FastAPI()
    >>> mount_viser(app, 8081, lambda: None)   # port, scene or callable
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import inspect
import itertools
import logging
import time
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING, Any

import httpx
import websockets
import websockets.exceptions
from fastapi import APIRouter, Depends, FastAPI, HTTPException, WebSocket, WebSocketException
from fastapi.responses import RedirectResponse, Response
from starlette.requests import HTTPConnection, Request
from starlette.websockets import WebSocketDisconnect

from server.scene_rate import REPORT_INTERVAL_S, SceneRate
from server.scene_roles import ViewerFrameFilter

if TYPE_CHECKING:
    from server.scene import Scene

__all__ = ["DROPPED_VIEW_ONLY", "VIEW_ONLY_CLIENT_MESSAGES", "build_viser_router",
           "mount_viser", "relay_http", "relay_ws", "ws_guard"]

_log = logging.getLogger(__name__)

_PASS_HEADERS = ("content-type", "content-encoding", "cache-control", "last-modified", "etag")
_UPSTREAM_HOST = "127.0.0.1"
_WS_POLICY_VIOLATION = 1008
_WS_UPSTREAM_DOWN = 1011
_WS_TRY_AGAIN = 1013
_CLIENT_IDS = itertools.count(1)

VIEW_ONLY_CLIENT_MESSAGES: frozenset[str] = frozenset(
    {"ViewerCameraMessage", "GetRenderResponseMessage"}
)
"""Client → server message types a read-only (viewer) connection may send upstream."""

DROPPED_VIEW_ONLY: dict[str, int] = {}
"""Per message type: how many client → server messages of read-only connections were
dropped (process-wide counters, for tests and diagnostics)."""


def _client_message_type(frame: bytes | str) -> str | None:
    """The ``type`` of a client → server viser frame (msgpack), or None if unreadable."""
    if isinstance(frame, str):
        return None
    try:
        import msgspec.msgpack

        msg = msgspec.msgpack.decode(frame)
    except Exception:
        return None
    kind = msg.get("type") if isinstance(msg, dict) else None
    return kind if isinstance(kind, str) else None


def _port_getter(target: Any) -> Callable[[], int]:
    if isinstance(target, int) and not isinstance(target, bool):
        port = target

        def fixed() -> int:
            return port

        return fixed
    if callable(target):
        return target  # type: ignore[no-any-return]
    if hasattr(target, "port"):
        return lambda: int(target.port)
    raise TypeError(
        f"viser target must be a Scene, a port int or a callable returning the port; "
        f"got {type(target).__name__}"
    )


def _headers_getter(target: Any, upstream_headers: Any) -> Callable[[], dict[str, str]]:
    """Where the relay gets the scene's access headers (see ``Scene.relay_headers``)."""
    if upstream_headers is not None:
        if callable(upstream_headers):
            return upstream_headers  # type: ignore[no-any-return]
        fixed = dict(upstream_headers)
        return lambda: dict(fixed)
    if hasattr(target, "relay_headers"):
        return target.relay_headers  # type: ignore[no-any-return]
    return dict


def ws_guard(
    auth_dependency: Callable[..., Any],
) -> Callable[[HTTPConnection], Awaitable[None]]:
    """Adapt a plain auth callable ``auth(conn) -> bool | None`` (may be async, may
    raise ``HTTPException``) into a dependency that works for HTTP *and* WebSocket.

    For HTTP a falsy result becomes ``401``; for WebSocket any refusal becomes a
    ``WebSocketException(1008)`` (policy violation, before accept).

    Use this when the console's check is a function of the connection rather than a
    FastAPI dependency tree; otherwise pass the dependency to :func:`mount_viser`
    directly.

    Examples:
        >>> dep = ws_guard(lambda conn: conn.headers.get("authorization") == "Bearer t")
    """

    async def _guard(conn: HTTPConnection) -> None:
        is_ws = conn.scope.get("type") == "websocket"
        try:
            result = auth_dependency(conn)
            if inspect.isawaitable(result):
                result = await result
        except HTTPException as exc:
            if is_ws:
                raise WebSocketException(
                    code=_WS_POLICY_VIOLATION, reason=str(exc.detail)[:100]
                ) from exc
            raise
        if result is False:
            if is_ws:
                raise WebSocketException(code=_WS_POLICY_VIOLATION, reason="not authenticated")
            raise HTTPException(
                status_code=401,
                detail="not authenticated: log in to the console to view the 3D scene",
            )

    return _guard


def build_viser_router(
    target: Scene | int | Callable[[], int],
    auth_dependency: Callable[..., Any],
    *,
    prefix: str = "/viser",
    allowed_origins: tuple[str, ...] = (),
    can_control: Callable[[HTTPConnection], Any] | None = None,
    upstream_headers: dict[str, str] | Callable[[], dict[str, str]] | None = None,
    rate: SceneRate | None = None,
) -> APIRouter:
    """The relay's routes (see the module docstring) as an ``APIRouter``.

    Args:
        target: the :class:`~server.scene.Scene`, its port, or a callable giving it.
        auth_dependency: FastAPI dependency run on every HTTP request and WebSocket
            handshake; it refuses by raising (``HTTPException`` /
            ``WebSocketException``).
        prefix: URL prefix, without a trailing slash.
        allowed_origins: extra browser origins (``"https://lab.example"``) allowed to
            open the WebSocket; the server's own origin (``Origin`` host equal to the
            ``Host`` header) and clients without an ``Origin`` header are always allowed.
        can_control: ``conn -> bool`` (may be async): may this WebSocket command the
            arms (drag, click)? If it returns False the connection is read-only (only
            :data:`VIEW_ONLY_CLIENT_MESSAGES` go upstream). None: every authenticated
            connection may.
        upstream_headers: headers sent to viser on every relayed request and handshake
            (the scene's access key); default: ``target.relay_headers()`` if the target
            has it.
        rate: the scene's :class:`~server.scene_rate.SceneRate`: every connection's
            lag is reported to it (``scene_hz`` back-off).
    """
    if not prefix.startswith("/") or prefix.endswith("/"):
        raise ValueError(f"prefix must start and not end with '/'; got {prefix!r}")
    get_port = _port_getter(target)
    get_headers = _headers_getter(target, upstream_headers)
    allowed = frozenset(o.rstrip("/").lower() for o in allowed_origins)
    router = APIRouter(dependencies=[Depends(auth_dependency)], include_in_schema=False)

    @router.get(prefix)
    async def viser_root(request: Request) -> Response:
        """Redirect to the prefix with a trailing slash."""
        q = request.url.query
        return RedirectResponse(prefix + "/" + (f"?{q}" if q else ""), status_code=307)

    @router.get(prefix + "/{path:path}")
    async def viser_http(request: Request, path: str) -> Response:
        """Relay viser's static client (index.html)."""
        return await relay_http(request, path, get_port(), get_headers())

    async def viser_ws(websocket: WebSocket, path: str = "") -> None:
        """Relay viser's WebSocket (subprotocol and binary frames both ways)."""
        if not _same_origin(websocket, allowed):
            # Cross-site WebSocket hijacking guard: browsers send the session cookie
            # on cross-origin handshakes, so a foreign page must not get the scene.
            await websocket.close(code=_WS_POLICY_VIOLATION, reason="origin not allowed")
            return
        read_only = False
        if can_control is not None:
            allowed_ctl = can_control(websocket)
            if inspect.isawaitable(allowed_ctl):
                allowed_ctl = await allowed_ctl
            read_only = not allowed_ctl
        await _relay_ws(websocket, f"ws://{_UPSTREAM_HOST}:{get_port()}/{path}",
                        read_only=read_only, headers=get_headers(), rate=rate)

    router.add_api_websocket_route(prefix, viser_ws)
    router.add_api_websocket_route(prefix + "/{path:path}", viser_ws)
    return router


def mount_viser(
    app: FastAPI,
    target: Scene | int | Callable[[], int],
    auth_dependency: Callable[..., Any],
    *,
    prefix: str = "/viser",
    allowed_origins: tuple[str, ...] = (),
    can_control: Callable[[HTTPConnection], Any] | None = None,
    upstream_headers: dict[str, str] | Callable[[], dict[str, str]] | None = None,
    rate: SceneRate | None = None,
) -> None:
    """Add the authenticated ``/viser/`` relay to ``app``.

    Args:
        app: the FastAPI app (``create_app`` calls this once).
        target: the running :class:`~server.scene.Scene`, its port, or a callable
            returning the port (lets the scene start after the app).
        auth_dependency: the console's auth dependency (must accept WebSocket
            connections too; wrap a plain ``conn -> bool`` check with :func:`ws_guard`).
        prefix: URL prefix (default ``/viser``).
        allowed_origins: extra browser origins allowed to open the WebSocket (the
            server's own origin always is); others are closed with 1008.
        can_control: ``conn -> bool``: may this WebSocket drag/click (command the
            arms)? False makes it read-only (see the module docstring).
        upstream_headers: headers for viser (the scene's access key); default
            ``target.relay_headers()`` when ``target`` is a Scene.
        rate: per-connection lag goes to this controller (``scene_hz`` back-off).

    Examples:
        >>> from fastapi import FastAPI
        >>> app = FastAPI()
        >>> mount_viser(app, lambda: 8081, ws_guard(lambda conn: True))
        >>> sorted({p for p in app.openapi().get("paths", {}) if p.startswith("/viser")})
        []
    """
    app.include_router(
        build_viser_router(target, auth_dependency, prefix=prefix,
                           allowed_origins=allowed_origins, can_control=can_control,
                           upstream_headers=upstream_headers, rate=rate)
    )


async def relay_http(request: Request, path: str, port: int,
                     headers: dict[str, str]) -> Response:
    """Relay one GET of viser's static client from ``127.0.0.1:port`` (with its key)."""
    if any(seg == ".." for seg in path.split("/")):
        raise HTTPException(status_code=404, detail="not found")
    url = f"http://{_UPSTREAM_HOST}:{port}/{path}"
    headers = {**headers,
               "accept-encoding": request.headers.get("accept-encoding", "identity")}
    try:
        async with httpx.AsyncClient(timeout=10.0) as client:
            req = client.build_request("GET", url, params=request.query_params, headers=headers)
            upstream = await client.send(req, stream=True)
            try:
                body = b"".join([chunk async for chunk in upstream.aiter_raw()])
            finally:
                await upstream.aclose()
    except httpx.HTTPError as exc:
        _log.warning("viser upstream unreachable at %s: %s", url, exc)
        raise HTTPException(
            status_code=502,
            detail="the 3D scene server is not reachable; is the scene running?",
        ) from exc
    out = {k: v for k, v in upstream.headers.items() if k.lower() in _PASS_HEADERS}
    out.setdefault("cache-control", "no-store")
    return Response(content=body, status_code=upstream.status_code, headers=out)


async def relay_ws(websocket: WebSocket, port: int, path: str, *, read_only: bool,
                   headers: dict[str, str], allowed_origins: tuple[str, ...] = (),
                   rate: SceneRate | None = None) -> None:
    """Relay one WebSocket to viser at ``127.0.0.1:port`` (Origin check first)."""
    allowed = frozenset(o.rstrip("/").lower() for o in allowed_origins)
    if not _same_origin(websocket, allowed):
        await websocket.close(code=_WS_POLICY_VIOLATION, reason="origin not allowed")
        return
    await _relay_ws(websocket, f"ws://{_UPSTREAM_HOST}:{port}/{path}", read_only=read_only,
                    headers=headers, rate=rate)


def _same_origin(websocket: WebSocket, allowed: frozenset[str]) -> bool:
    origin = websocket.headers.get("origin")
    if origin is None:
        return True  # not a browser (browsers always send Origin on WebSocket handshakes)
    origin_l = origin.rstrip("/").lower()
    if origin_l in allowed:
        return True
    host = websocket.headers.get("host", "").lower()
    _, sep, netloc = origin_l.partition("://")
    return bool(sep) and bool(host) and netloc == host


async def _relay_ws(websocket: WebSocket, upstream_url: str, *, read_only: bool = False,
                    headers: dict[str, str] | None = None,
                    rate: SceneRate | None = None) -> None:
    offered = [p for p in websocket.scope.get("subprotocols", []) if p.startswith("viser-v")]
    try:
        upstream = await websockets.connect(
            upstream_url,
            subprotocols=offered or None,  # type: ignore[arg-type]
            additional_headers=headers or None,
            max_size=50 * 1024 * 1024,
            compression=None,
            open_timeout=10.0,
            ping_interval=None,
        )
    except (TimeoutError, OSError, websockets.exceptions.WebSocketException) as exc:
        _log.warning("viser upstream websocket unreachable at %s: %s", upstream_url, exc)
        await websocket.close(code=_WS_UPSTREAM_DOWN, reason="3D scene server not reachable")
        return
    await websocket.accept(subprotocol=upstream.subprotocol)
    close_code: list[tuple[int, str]] = []

    async def client_to_upstream() -> None:
        while True:
            msg = await websocket.receive()
            if msg["type"] == "websocket.disconnect":
                close_code.append((1000, ""))
                return
            data = msg.get("bytes") if msg.get("bytes") is not None else msg.get("text")
            if data is None:
                continue
            if read_only:
                kind = _client_message_type(data)
                if kind not in VIEW_ONLY_CLIENT_MESSAGES:
                    key = kind or "<unreadable>"
                    DROPPED_VIEW_ONLY[key] = DROPPED_VIEW_ONLY.get(key, 0) + 1
                    continue
            await upstream.send(data)

    # a viewer's browser gets the E-STOP disabled, not a button that does nothing
    viewer_frames = ViewerFrameFilter() if read_only else None
    # Frames wait in a per-connection queue: the age of the oldest unsent one is this
    # client's lag, which the scene's rate controller reads (see server.scene_rate).
    pending: collections.deque[tuple[float, bytes | str]] = collections.deque()
    pending_bytes = [0]
    wake = asyncio.Event()
    client_id = f"ws-{next(_CLIENT_IDS)}"
    backlog_limit = rate.max_backlog_bytes if rate is not None else None
    too_slow: list[bool] = []

    def lag_now() -> float:
        return time.monotonic() - pending[0][0] if pending else 0.0

    async def upstream_reader() -> None:
        try:
            async for data in upstream:
                if isinstance(data, bytes) and viewer_frames is not None:
                    data = viewer_frames(data)
                pending.append((time.monotonic(), data))
                pending_bytes[0] += len(data)
                wake.set()
                if backlog_limit is not None and pending_bytes[0] > backlog_limit:
                    # viser's frames are incremental: rather than drop some, make the
                    # browser reconnect and fetch the whole scene afresh
                    too_slow.append(True)
                    close_code.append((_WS_TRY_AGAIN, "client too slow for the 3D scene"))
                    return
        except websockets.exceptions.ConnectionClosed:
            pass
        code = upstream.close_code
        close_code.append((code, upstream.close_reason or "") if code is not None else (1000, ""))

    async def client_sender() -> None:
        while True:
            while not pending:
                wake.clear()
                await wake.wait()
            _, data = pending[0]
            if isinstance(data, bytes):
                await websocket.send_bytes(data)
            else:
                await websocket.send_text(data)
            pending.popleft()
            pending_bytes[0] -= len(data)
            if rate is not None:
                rate.report(client_id, lag_now())

    async def lag_reporter() -> None:
        # a client whose send blocks completes no send: report its lag from here too
        while True:
            await asyncio.sleep(REPORT_INTERVAL_S)
            if rate is not None:
                rate.report(client_id, lag_now())

    async def upstream_to_client() -> None:
        inner = [asyncio.create_task(upstream_reader()), asyncio.create_task(client_sender())]
        if rate is not None:
            inner.append(asyncio.create_task(lag_reporter()))
        try:
            done, _ = await asyncio.wait(inner[:2], return_when=asyncio.FIRST_COMPLETED)
            if inner[0] in done and not too_slow:
                # upstream ended: flush what is queued (for a while) before closing
                flush_until = time.monotonic() + 5.0
                while pending and not inner[1].done() and time.monotonic() < flush_until:
                    await asyncio.sleep(0.01)
        finally:
            for t in inner:
                t.cancel()
            for t in inner:
                with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect,
                                         websockets.exceptions.ConnectionClosed, RuntimeError):
                    await t
            if rate is not None:
                if too_slow:
                    rate.disconnected_for_backlog(client_id)
                else:
                    rate.release(client_id)

    tasks = [
        asyncio.create_task(client_to_upstream()),
        asyncio.create_task(upstream_to_client()),
    ]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(
                asyncio.CancelledError,
                WebSocketDisconnect,
                websockets.exceptions.ConnectionClosed,
                RuntimeError,
            ):
                await t
        await upstream.close()
        code, reason = close_code[0] if close_code else (1000, "")
        if code in (1005, 1006):  # not sendable in a close frame
            code = 1000
        with contextlib.suppress(RuntimeError, WebSocketDisconnect):
            await websocket.close(code=code, reason=reason)
