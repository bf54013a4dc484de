"""``create_app(settings) -> FastAPI``: the lab server (nothing is built at import).

Start-up (the lifespan): open the database (WAL, migrations), merge the real-time
nodes' recovery files pairwise (:func:`server.nodes.merge_node_recovery`), import
recovery files and mark interrupted runs ``aborted``, create and print the first admin
token if there is none, start the trial supervisor and the Viser scene (loopback,
relayed under ``/viser/``). Shut-down: stop running trials safely (real-time: both
nodes stop, their records are stored), close the scene and the database.

Example::

    >>> from server.app import create_app
    >>> from server.settings import Settings
    >>> app = create_app(Settings(db_path="/tmp/doctest-encbilat.db"))
    >>> app.title
    'encbilat lab server'
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import sqlite3
import sys
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from encbilat import __version__
from server import auth, crud
from server.deps import AppContext, get_principal, require_role
from server.executors import make_executor
from server.live import LiveHub
from server.nodes import NodeBackend, merge_node_recovery
from server.origin import WebSocketOriginGuard
from server.realtime import RealtimeBackend, RealtimeUnavailable
from server.recovery import import_recovery_files
from server.routes import ROUTERS
from server.routes.replay import mount_replay_relay
from server.scene_feed import SceneBridge
from server.settings import Settings, get_settings
from server.storage import Storage, StorageClosedError, StorageUnavailable
from server.supervisor import Conflict, Supervisor
from server.trials import load_backend
from server.viser_proxy import mount_viser

__all__ = ["API_PREFIX", "create_app", "mount_console"]

log = logging.getLogger("encbilat.server")
API_PREFIX = "/api/v1"


UPLOAD_PATHS = ("/api/v1/trajectories",)
"""POST paths whose bodies may be up to ``max_upload_bytes`` (trajectory CSV uploads)."""


class BodySizeLimit:
    """ASGI middleware: refuse request bodies over ``max_bytes`` with 413.

    A declared ``Content-Length`` over the limit is refused at once. A body without one
    (chunked) is read here up to the limit and then handed on; one byte more and the
    answer is 413 (raising from ``receive`` inside the app would surface as FastAPI's
    400 "error parsing the body").
    """

    def __init__(self, app: ASGIApp, max_bytes: int, upload_bytes: int | None = None) -> None:
        self.app, self.max_bytes = app, max_bytes
        self.upload_bytes = upload_bytes if upload_bytes is not None else max_bytes

    def _limit(self, scope: Scope) -> tuple[int, bytes]:
        path = scope.get("path", "")
        if scope.get("method") in ("POST", "PUT") and path.rstrip("/") in UPLOAD_PATHS:
            return self.upload_bytes, b"max_upload_bytes"
        return self.max_bytes, b"max_body_bytes"

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit, setting = self._limit(scope)
        declared = None
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                if not value.isdigit():
                    await self._reject(send, limit, setting, 400)
                    return
                declared = int(value)
        if declared is not None and declared > limit:
            await self._reject(send, limit, setting)
            return
        if declared is not None:
            await self._pass_counted(scope, receive, send, limit, setting)
            return
        # No Content-Length (chunked or none): buffer up to the limit first.
        chunks: list[bytes] = []
        seen = 0
        while True:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            if msg["type"] != "http.request":
                continue
            body = msg.get("body", b"")
            seen += len(body)
            if seen > limit:
                await self._reject(send, limit, setting)
                return
            chunks.append(body)
            if not msg.get("more_body", False):
                break
        whole = b"".join(chunks)
        delivered = False

        async def replay() -> Message:
            nonlocal delivered
            if not delivered:
                delivered = True
                return {"type": "http.request", "body": whole, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _pass_counted(self, scope: Scope, receive: Receive, send: Send,
                            limit: int, setting: bytes) -> None:
        seen = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:  # more than the client declared
                    raise _TooLarge
            return msg

        async def tracking_send(msg: Message) -> None:
            nonlocal started
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except _TooLarge:
            if not started:
                await self._reject(send, limit, setting)

    async def _reject(self, send: Send, limit: int, setting: bytes,
                      status: int = 413) -> None:
        if status == 413:
            body = (b'{"detail":"request body too large: the limit is %d bytes '
                    b'(setting %s)"}' % (limit, setting))
        else:
            body = b'{"detail":"malformed Content-Length header"}'
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


class _TooLarge(Exception):
    pass


def _private_dir(path: Path) -> None:
    """Create ``path`` owner-only (0700); an existing directory is left as the admin made it."""
    if not path.exists():
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        path.chmod(0o700)


def recover(ctx: AppContext, *, skip: Any = ()) -> int:
    """Merge the nodes' recovery files pairwise and import every recovery file.

    Called at start-up and then every few seconds by the supervisor (files a node
    writes after a restart still reach the archive); returns the rows added.
    """
    s = ctx.settings

    def run_config(run_id: int) -> dict[str, Any] | None:
        with ctx.storage.reader() as db:
            run = crud.get_run(db, run_id)
        return run["config"] if run else None

    for merged in merge_node_recovery(s.recovery_dir, configs=run_config, skip=skip):
        log.warning("recovery: merged the real-time nodes' records into %s", merged)
    reports = import_recovery_files(ctx.storage, s.recovery_dir, skip=skip)
    for r in reports:
        log.warning("recovery file %s: run %d, %d rows, %d added%s", r.path, r.run_id,
                    r.rows_in_file, r.rows_added, f", error: {r.error}" if r.error else "")
    return sum(r.rows_added for r in reports)


def _startup(ctx: AppContext) -> None:
    s = ctx.settings
    for d in (s.recovery_dir, s.resolved_node_work_dir()):
        _private_dir(Path(d))
    ctx.storage.open()
    recover(ctx)
    aborted = ctx.storage.write(lambda db: crud.mark_interrupted(
        db, reason="server stopped during the trial (crash or kill); no recovery file "
        "was found, samples stored before the stop are kept"))
    if aborted:
        log.warning("marked interrupted runs as aborted: %s", aborted)

    def bootstrap(db: Any) -> str | None:
        if db.execute("SELECT count(*) FROM tokens").fetchone()[0]:
            return None
        _, token = auth.create_token(db, role="admin", name="bootstrap-admin",
                                     created_by="server first start")
        crud.audit(db, actor="server", action="token.create", target="bootstrap-admin",
                   detail={"role": "admin"})
        return token

    token = ctx.storage.write(bootstrap)
    if token is not None:
        # Printed exactly once, on the first start with an empty database.
        print("encbilat serve: empty database, created the first admin token "
              "(shown only now, store it safely):", flush=True)
        print(f"encbilat serve: admin token: {token}", flush=True)
    ctx.supervisor.start()
    bridge = ctx.extra.get("scene_bridge")
    if bridge is not None:
        bridge.start()
        print(f"encbilat serve: 3D scene on 127.0.0.1:{bridge.port} (loopback only), "
              f"relayed at /viser/ (direct connections are refused)", flush=True)
    host = "127.0.0.1" if s.host in ("0.0.0.0", "::") else s.host  # noqa: S104
    print(f"encbilat serve: console at http://{host}:{s.port}/  "
          f"(API docs at http://{host}:{s.port}/docs, database {s.db_path})", flush=True)


def mount_console(app: FastAPI, settings: Settings) -> Path | None:
    """Serve the web console at ``/``: ``web/dist`` if it exists, else ``web/``.

    This is the hook for the console's static files; it must be called after every
    API router is included (the mount at ``/`` catches everything else).
    """
    web = settings.resolved_web_dir()
    if web is None:
        @app.get("/", include_in_schema=False)
        def _no_console() -> HTMLResponse:
            return HTMLResponse("<!doctype html><title>encbilat</title><h1>encbilat lab "
                                "server</h1><p>No console build found (web/). The API is at "
                                f"<a href='/docs'>/docs</a> ({API_PREFIX}).</p>")
        return None
    from fastapi.staticfiles import StaticFiles

    # uPlot comes from npm (web/package-lock.json), served by us: no CDN.
    uplot = web / "node_modules" / "uplot" / "dist"
    if not uplot.is_dir():
        uplot = web.parent / "node_modules" / "uplot" / "dist"  # web/dist build layout
    if uplot.is_dir():
        app.mount("/vendor/uplot", StaticFiles(directory=uplot), name="uplot")
    else:
        log.warning("uPlot not found under %s: run 'npm ci' in web/ (scripts/serve.sh "
                    "does) or the console's plots will not load", web / "node_modules")
    app.mount("/", StaticFiles(directory=web, html=True), name="console")
    return web


def create_app(settings: Settings | None = None, *,
               realtime: RealtimeBackend | None = None) -> FastAPI:
    """Build the lab server app (routers, middleware, lifespan) for ``settings``."""

    s = settings or get_settings()
    storage = Storage(s.db_path, batch_interval_s=s.writer_interval_s,
                      retry_s=s.storage_retry_s)
    hub = LiveHub()
    backend = load_backend(s.trial_backend)
    if realtime is None and s.realtime_enabled:
        realtime = NodeBackend(s.resolved_node_work_dir(), s.recovery_dir,
                               realtime_priority=s.node_realtime_priority)
    supervisor = Supervisor(storage, hub, backend_spec=s.trial_backend,
                            workers=s.batch_workers, recovery_dir=s.recovery_dir,
                            realtime=realtime, shutdown_timeout_s=s.shutdown_timeout_s,
                            key_rotation_interval_s=s.key_rotation_interval_s,
                            executor=make_executor(s))
    supervisor.recovery_scan = lambda active: recover(ctx, skip=active)
    ctx = AppContext(settings=s, storage=storage, supervisor=supervisor, hub=hub,
                     backend=backend, limiter=auth.LoginLimiter(
                         max_failures=s.login_max_failures, window_s=s.login_window_s,
                         max_backoff_s=s.login_lockout_max_s))
    bridge = None
    if s.viser_enabled:

        bridge = SceneBridge(hub, supervisor, port=s.viser_port, rate_hz=s.scene_hz,
                             min_hz=s.scene_min_hz)
        ctx.extra["scene_bridge"] = bridge

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        _startup(ctx)
        try:
            yield
        finally:
            print("encbilat serve: shutting down; stopping trials and storing records",
                  file=sys.stderr, flush=True)
            supervisor.shutdown()
            exporter = ctx.extra.get("exporter")
            if exporter is not None:  # export workers (server.export), if any started
                exporter.close()
            replays = ctx.extra.get("replays")
            if replays is not None:  # 3D replay scenes (server.scene_replay)
                replays.close_all()
            if bridge is not None:
                try:
                    bridge.close()
                except Exception:  # the scene must not keep the records from closing
                    log.exception("closing the 3D scene failed")
            storage.close()

    app = FastAPI(title="encbilat lab server", version=__version__, lifespan=lifespan,
                  description="Encrypted four-channel bilateral teleoperation: trials, "
                  "samples, keys, plant models, safety. Authenticate with "
                  "'Authorization: Bearer <token>' (or the console's session cookie).")
    app.state.ctx = ctx
    app.add_middleware(BodySizeLimit, max_bytes=s.max_body_bytes,
                       upload_bytes=s.max_upload_bytes)

    # Every WebSocket (/api/v1/live, /viser/ and any later one) gets the Origin check.
    app.add_middleware(WebSocketOriginGuard, allowed_origins=s.allowed_origins)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"loc": list(e.get("loc", ())), "msg": e.get("msg", ""),
                   "type": e.get("type", "")} for e in exc.errors()]
        summary = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}"
                            for e in errors)
        return JSONResponse(status_code=422, content={
            "detail": errors, "message": f"invalid request: {summary}"})

    @app.exception_handler(Conflict)
    async def _conflict(request: Request, exc: Conflict) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": str(exc)})

    @app.exception_handler(StorageUnavailable)
    @app.exception_handler(StorageClosedError)
    @app.exception_handler(sqlite3.OperationalError)
    @app.exception_handler(concurrent.futures.TimeoutError)
    async def _storage_down(request: Request, exc: Exception) -> JSONResponse:
        # Never a bare 500 for a database that cannot be written: say why, and that
        # trying again later is the remedy (running trials keep their rows in memory
        # and retry; see server.storage).
        reason = str(exc) or type(exc).__name__
        if isinstance(exc, concurrent.futures.TimeoutError):
            reason = "the database did not answer in time"
        log.error("%s %s: storage unavailable: %s", request.method, request.url.path, reason)
        return JSONResponse(status_code=503, headers={"Retry-After": "2"}, content={
            "detail": f"storage unavailable: {reason}", "storage_error": reason})

    @app.exception_handler(RealtimeUnavailable)
    async def _no_rt(request: Request, exc: RealtimeUnavailable) -> JSONResponse:
        return JSONResponse(status_code=409, content={"detail": str(exc)})

    for router in ROUTERS:
        app.include_router(router, prefix=API_PREFIX)
    if bridge is not None:
        _mount_scene(app, ctx, bridge)
    mount_console(app, s)  # last: it catches every other path
    return app


def _mount_scene(app: FastAPI, ctx: AppContext, bridge: Any) -> None:
    """The ``/viser/`` relay: any viewer watches; drags/clicks need ``viser_control_role``."""

    control_role = ctx.settings.viser_control_role

    def can_control(conn: Any) -> bool:
        try:
            principal = get_principal(conn, ctx)
        except Exception:  # unauthenticated: already refused by the route
            return False
        return auth.role_allows(principal.role, control_role)

    mount_viser(app, lambda: bridge.port, require_role("viewer"), can_control=can_control,
                allowed_origins=tuple(ctx.settings.allowed_origins),
                upstream_headers=bridge.relay_headers, rate=bridge.rate)
    mount_replay_relay(app, ctx)  # /viser-replay/<id>/: archived runs, read-only
