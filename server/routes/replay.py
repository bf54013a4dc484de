"""3D replay of archived runs (:mod:`server.scene_replay`) and the live scene's state.

* ``POST /runs/{id}/replay`` opens a replay (viewer role: replay is read-only) and
  answers its id, the scene URL (``/viser-replay/<id>/``) and the cursor;
* ``GET /replays/{rid}`` — the cursor and the pose the replay scene's arms hold;
* ``PUT /replays/{rid}/cursor`` ``{"t": s}`` or ``{"index": k}`` — move the cursor;
* ``DELETE /replays/{rid}`` — close it;
* ``GET /scene`` — the live scene's push rate and back-off state
  (:class:`server.scene_rate.SceneRate`) and the pose its arms hold.

A session belongs to the principal that opened it (admins may use any); someone
else's id answers 404, as an unknown one does.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Path, Response, WebSocket, status
from fastapi.responses import RedirectResponse
from pydantic import BaseModel, ConfigDict, Field, model_validator
from starlette.concurrency import run_in_threadpool
from starlette.requests import HTTPConnection, Request

from server.deps import (
    AppContext,
    CtxDep,
    ViewerDep,
    get_principal,
    require_role,
    require_run,
)
from server.scene_replay import ReplayLimit, ReplayManager, ReplaySession
from server.schemas import DbId
from server.viser_proxy import relay_http, relay_ws

__all__ = ["mount_replay_relay", "replays", "router"]

router = APIRouter(tags=["replay"])

ReplayId = Annotated[str, Path(min_length=8, max_length=64, pattern=r"^[A-Za-z0-9_-]+$")]


class Cursor(BaseModel):
    """Where to put a replay's cursor: a time or a sample index (exactly one)."""

    model_config = ConfigDict(extra="forbid")
    t: float | None = Field(None, allow_inf_nan=False, description="time (s); the "
                            "nearest stored sample is shown")
    index: int | None = Field(None, ge=0, description="stored sample index (0-based)")

    @model_validator(mode="after")
    def _one(self) -> Cursor:
        if (self.t is None) == (self.index is None):
            raise ValueError("give exactly one of t (seconds) or index (sample)")
        return self


def replays(ctx: AppContext) -> ReplayManager:
    """The app's replay sessions (created on first use, closed by the app's lifespan)."""
    m = ctx.extra.get("replays")
    if m is None:
        s = ctx.settings
        if not s.viser_enabled:
            raise HTTPException(status.HTTP_409_CONFLICT,
                                detail="the 3D scene is off on this server (viser_enabled)")
        m = ctx.extra.setdefault("replays", ReplayManager(
            max_sessions=s.replay_max_sessions, idle_s=s.replay_idle_s,
            max_rows=s.replay_max_rows))
    return m  # type: ignore[no-any-return]


def _session(ctx: AppContext, rid: str, name: str, role: str) -> ReplaySession:
    m = ctx.extra.get("replays")
    s = m.get(rid) if m is not None else None
    if s is None or not s.allowed(name, role):
        raise HTTPException(status.HTTP_404_NOT_FOUND,
                            detail=f"replay {rid[:6]}… is not open (closed after "
                            f"{ctx.settings.replay_idle_s:.0f} s unused, or not yours); "
                            "open it again from the run page")
    return s


@router.post("/runs/{run_id}/replay", status_code=status.HTTP_201_CREATED)
async def open_replay(run_id: DbId, who: ViewerDep, ctx: CtxDep) -> dict[str, Any]:
    """Open a 3D replay of an archived run (its own read-only scene)."""
    manager = replays(ctx)

    def work() -> dict[str, Any]:
        with ctx.storage.reader() as db:
            run = require_run(db, run_id)
            if run.get("status") in ("queued", "running"):
                raise HTTPException(status.HTTP_409_CONFLICT, detail=(
                    f"run {run_id} is {run['status']}: watch it live on the Live page; "
                    "its replay opens once it has ended"))
            if not run.get("n_samples"):
                raise HTTPException(status.HTTP_409_CONFLICT,
                                    detail=f"run {run_id} has no stored samples to replay")
            try:
                return manager.open(db, run, who.name).state()
            except ReplayLimit as exc:
                raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS,
                                    detail=str(exc)) from exc
            except ValueError as exc:
                raise HTTPException(status.HTTP_409_CONFLICT, detail=str(exc)) from exc

    return await run_in_threadpool(work)


@router.get("/replays/{rid}")
def replay_state(rid: ReplayId, who: ViewerDep, ctx: CtxDep) -> dict[str, Any]:
    """The replay's cursor and the pose its scene's arms hold."""
    return _session(ctx, rid, who.name, who.role).state()


@router.put("/replays/{rid}/cursor")
def replay_seek(rid: ReplayId, body: Cursor, who: ViewerDep, ctx: CtxDep) -> dict[str, Any]:
    """Move the replay's cursor to a time (nearest stored sample) or a sample index."""
    s = _session(ctx, rid, who.name, who.role)
    if body.index is not None:
        if body.index >= len(s.track):
            raise HTTPException(status.HTTP_422_UNPROCESSABLE_ENTITY,
                                detail=f"index: must be < {len(s.track)} (the run's samples)")
        return s.seek_index(body.index)
    assert body.t is not None
    return s.seek_time(body.t)


@router.delete("/replays/{rid}", status_code=status.HTTP_204_NO_CONTENT)
def replay_close(rid: ReplayId, who: ViewerDep, ctx: CtxDep) -> Response:
    """Close the replay (its scene server stops)."""
    s = _session(ctx, rid, who.name, who.role)
    replays(ctx).close(s.id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get("/scene")
def live_scene(_: ViewerDep, ctx: CtxDep) -> dict[str, Any]:
    """The live scene: push rate and back-off (``scene_hz``), the pose its arms hold."""
    bridge = ctx.extra.get("scene_bridge")
    if bridge is None or bridge.scene is None:
        raise HTTPException(status.HTTP_409_CONFLICT,
                            detail="the 3D scene is off on this server (viser_enabled)")
    scene = bridge.scene
    pose = {name: dict(zip(a.joint_names, a.joint_angles)) for name, a in scene.arms.items()}
    m = ctx.extra.get("replays")
    return {"rate": bridge.rate.state(), "feed_rate_hz": scene.feed_rate_hz, "pose": pose,
            "arm": scene.arm.name, "joints": list(scene.arm.names),
            "last_target": scene.last_target, "replays_open": len(m) if m is not None else 0}


def mount_replay_relay(app: FastAPI, ctx: AppContext) -> None:
    """``/viser-replay/<id>/``: the replay scenes, relayed read-only behind the login.

    Like ``/viser/`` (:mod:`server.viser_proxy`): the relay presents the replay scene's
    own access key upstream, checks the WebSocket's Origin, and forwards only camera
    messages from the browser (a replay commands nothing).
    """


    viewer = require_role("viewer")
    sub = APIRouter(dependencies=[Depends(viewer)], include_in_schema=False)

    def lookup(conn: HTTPConnection, rid: str) -> ReplaySession:
        p = get_principal(conn, ctx)
        return _session(ctx, rid, p.name, p.role)

    @sub.get("/viser-replay/{rid}")
    async def replay_root(request: Request, rid: ReplayId) -> Response:
        """Redirect to the replay's prefix with a trailing slash."""
        lookup(request, rid)
        return RedirectResponse(f"/viser-replay/{rid}/", status_code=307)

    @sub.get("/viser-replay/{rid}/{path:path}")
    async def replay_http(request: Request, rid: ReplayId, path: str) -> Response:
        """Relay the replay scene's static client."""
        s = lookup(request, rid)
        return await relay_http(request, path, s.scene.port, s.scene.relay_headers())

    async def replay_ws(websocket: WebSocket, rid: str, path: str = "") -> None:
        try:
            s = lookup(websocket, rid)
        except HTTPException:
            await websocket.close(code=1008, reason="replay not open")
            return
        await relay_ws(websocket, s.scene.port, path, read_only=True,
                       headers=s.scene.relay_headers(),
                       allowed_origins=tuple(ctx.settings.allowed_origins))

    sub.add_api_websocket_route("/viser-replay/{rid}", replay_ws)
    sub.add_api_websocket_route("/viser-replay/{rid}/{path:path}", replay_ws)
    app.include_router(sub)
