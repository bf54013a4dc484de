"""A viewer's browser gets the scene's E-STOP disabled; an operator's stays enabled.

Real Viser scene on loopback, the real relay (server.viser_proxy) in uvicorn, wire-level
websocket clients that speak viser's protocol (server.scene_wire).
"""

from __future__ import annotations

import asyncio
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi import FastAPI, HTTPException
from starlette.requests import HTTPConnection
from test_scene_relay import serve

from server.scene import Scene
from server.scene_roles import VIEWER_ESTOP_HINT, ViewerFrameFilter
from server.scene_wire import ViserWireClient
from server.viser_proxy import mount_viser

OPERATOR = {"Authorization": "Bearer op"}
VIEWER = {"Authorization": "Bearer viewer"}


def any_user(conn: HTTPConnection) -> None:
    if conn.headers.get("authorization") not in ("Bearer op", "Bearer viewer"):
        raise HTTPException(status_code=401, detail="not authenticated")


@pytest.fixture(scope="module")
def relay() -> Iterator[tuple[Scene, str]]:
    scene = Scene(port=0)
    app = FastAPI()
    mount_viser(app, scene, any_user,
                can_control=lambda c: c.headers.get("authorization") == "Bearer op")
    try:
        with serve(app) as addr:
            yield scene, addr
    finally:
        scene.close()


async def estop_button(addr: str, headers: dict) -> tuple[dict, bool]:
    async with ViserWireClient(f"ws://{addr}/viser", headers=headers) as c:
        msg = await c.wait_for(lambda m: m["type"] == "GuiButtonMessage"
                               and m["props"]["label"] == "E-STOP")
        await c.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
        return msg, True


def test_viewer_gets_a_disabled_estop_operator_an_enabled_one(relay) -> None:
    scene, addr = relay
    viewer, _ = asyncio.run(asyncio.wait_for(estop_button(addr, VIEWER), 30))
    assert viewer["props"]["disabled"] is True
    assert viewer["props"]["hint"] == VIEWER_ESTOP_HINT
    op, _ = asyncio.run(asyncio.wait_for(estop_button(addr, OPERATOR), 30))
    assert op["props"]["disabled"] is False

    async def poses_still_flow() -> None:
        async with ViserWireClient(f"ws://{addr}/viser", headers=VIEWER) as c:
            await c.wait_for(lambda m: m["type"] == "ReplayDoneMessage")
            assert scene.update({"theta_l_yaw": 0.5}, force=True)
            want = [np.cos(0.25), 0.0, 0.0, np.sin(0.25)]
            await c.wait_for(lambda m: m["type"] == "SetOrientationMessage"
                             and m["name"] == "/arms/leader/yaw"
                             and np.allclose(m["wxyz"], want, atol=1e-9))

    asyncio.run(asyncio.wait_for(poses_still_flow(), 30))


def test_filter_keeps_other_frames_and_forces_updates() -> None:
    f = ViewerFrameFilter()
    assert f(b"short") == b"short"
    junk = (8).to_bytes(8, "little") + (4).to_bytes(8, "little") + b"abcd"
    assert f(junk) == junk  # not zstd: passed through untouched
    f.estop_uuids.add("u1")
    assert f._disable({"type": "GuiUpdateMessage", "uuid": "u1", "updates": {"disabled": False}})
    assert not f._disable({"type": "GuiUpdateMessage", "uuid": "u2", "updates": {}})
